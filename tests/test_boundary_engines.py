"""The learned boundary's correction does not depend on the batch a pose comes in nor on
the engine that runs it: SOMLimiter.correct of a batch against the same poses one at a
time, and JointLimits.apply_batch under the python and numba engines, bit for bit
(near-ties between two boundary points made rounding-level differences in the map's
answer move the correction by ~1e-6)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from jointlimit.geometry import quaternion as quat
from jointlimit.runtime.attach import JointLimits
from jointlimit.som.limiter import JAX_MIN_BATCH, SOMLimiter
from jointlimit.som.maps import default_map_path, load_map

BALL = (
    '<mujoco><worldbody><body><joint name="b" type="ball"/><geom size=".1"/>'
    "</body></worldbody></mujoco>"
)
# a pose near a tie of two boundary points (|q| = 1 - 1e-16): its batch answer, its
# python-engine answer and its single answer differed by up to 9.2e-7
TIED = np.array([0.9693609477663054, 0.09193210129119476, 0.22647810014762504, 0.02440311150893831])


@pytest.fixture(scope="module")
def shipped():
    return load_map(default_map_path())


@pytest.fixture(scope="module")
def poses(shipped):
    rng = np.random.default_rng(5)
    w = quat.normalize(np.asarray(shipped.weights))
    pick = rng.choice(len(w), 40, replace=False)
    near = quat.normalize(w[pick] + rng.normal(scale=0.03, size=(40, 4)))
    far = quat.normalize(rng.normal(size=(40, 4)))
    return np.concatenate([TIED[None], near, far, w[pick[:10]]])


@pytest.mark.parametrize("twist", ["zero", "free"])
@pytest.mark.parametrize("mode", ["bisect", "threshold"])
def test_batch_answer_is_each_pose_alone(shipped, poses, twist, mode):
    lim = SOMLimiter(shipped, mode=mode, twist=twist)
    assert lim.boundary is not None
    batch = lim.correct(poses)
    single = np.array([lim.correct(q) for q in poses])
    assert np.array_equal(batch, single)
    # a pose's answer is the same in any batch, of any shape
    assert np.array_equal(lim.correct(poses[::-1]), single[::-1])
    assert np.array_equal(lim.correct(poses[:9].reshape(3, 3, 4)), single[:9].reshape(3, 3, 4))
    # some poses moved (the test compares corrections, not only unchanged rows)
    assert np.count_nonzero(np.any(batch != poses, axis=1)) > 10


@pytest.mark.parametrize("twist", ["zero", "free"])
def test_tied_pose_in_a_large_batch(shipped, poses, twist):
    # batches from JAX_MIN_BATCH rows on took the map's answer in float32 (JAX)
    lim = SOMLimiter(shipped, twist=twist)
    held = poses[lim.is_valid(poses)][:3]
    assert len(held) == 3
    # (TIED's swing alone is accepted: with twist free, the first rejected pose instead)
    pose = TIED if twist == "zero" else poses[~lim.is_valid(poses)][0]
    big = np.concatenate([pose[None], np.tile(held, (JAX_MIN_BATCH // 3 + 1, 1))])
    alone = lim.correct(pose)
    assert not lim.is_valid(pose) and lim.is_valid(alone)
    out = lim.correct(big)
    assert np.array_equal(out[0], alone)
    assert np.array_equal(out[1:], big[1:])


@pytest.mark.parametrize("twist", ["zero", "free"])
def test_python_and_numba_engines_agree(shipped, poses, twist):
    pytest.importorskip("numba")
    model = mujoco.MjModel.from_xml_string(BALL)
    lim = SOMLimiter(shipped, twist=twist)
    out = {}
    for engine in ("python", "numba"):
        limits = JointLimits(model, {"b": lim}, engine=engine, clip_velocity=False)
        assert limits.engine == engine
        q = poses.copy()
        limits.apply_batch(q)
        out[engine] = q
    assert np.array_equal(out["python"], out["numba"])
    # the input's own bits where |q|^2 is within 1e-12 of 1 (as apply and the kernels)
    assert np.array_equal(out["python"][0], lim.correct(TIED))
    moved = np.any(out["python"] != poses, axis=1)
    assert moved.sum() > 10
    assert np.array_equal(out["python"][~moved], poses[~moved])


@pytest.mark.parametrize("twist", ["zero", "free"])
def test_corrections_are_accepted(shipped, poses, twist):
    # four of these arc entries sat ~1e-17 inside a facet: with twist free, the
    # rejoined pose's swing (split off again) fell outside by a rounding
    r = quat.normalize(np.random.default_rng(0).normal(size=(1500, 4)))
    q = np.concatenate([r[[190, 596, 1224, 1473]], poses])
    lim = SOMLimiter(shipped, twist=twist)
    out = lim.correct(q)
    assert np.count_nonzero(~lim.is_valid(q)) > 10
    assert lim.is_valid(out).all()
    # accepted answers stay put (the correction of a correction is itself)
    assert np.array_equal(lim.correct(out), out)
    if twist == "free":  # the twist is kept
        t_in = quat.swing_twist(q, lim.axis)[1]
        t_out = quat.swing_twist(out, lim.axis)[1]
        assert np.allclose(np.abs(np.sum(t_in * t_out, axis=1)), 1.0, atol=1e-12)
