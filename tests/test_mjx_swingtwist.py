"""jointlimit.mjx: the swing-twist limit against the numba engine; per-world limits and
``forward=True`` in the limited MJX step.

The reference is ``JointLimits(..., engine="numba").apply_batch`` on the same states.
Two swing-twist joints (an ellipse with an asymmetric twist range in a turned frame, a
narrow ellipse with a zero-width twist range, its own swing axes and the joint's frame)
share one compilation; a circle with the whole twist range, which is
``SwingCone(twist="free")``, is checked against the JAX cone on the arm.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("mujoco.mjx") is None, reason="mujoco-mjx is not installed"
)

jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from jointlimit.geometry import quaternion as quat  # noqa: E402
from jointlimit.geometry.cone import SwingCone  # noqa: E402
from jointlimit.geometry.swingtwist import SwingTwistLimit  # noqa: E402
from jointlimit.runtime.attach import JointLimits  # noqa: E402
from jointlimit.som.maps import models_dir  # noqa: E402

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from mjx_for_tests import ball_chain_xml, float32_answers, numba_answers
except ImportError:  # tests/ imported as a package
    from tests.mjx_for_tests import ball_chain_xml, float32_answers, numba_answers

LIMITS = {
    "b0": SwingTwistLimit((40.0, 25.0), (-30.0, 50.0)),
    "b1": SwingTwistLimit((15.0, 60.0), (0.0, 0.0), axis=(1.0, 1.0, 0.0), swing_axis=(0, 0, 1)),
}


N_STATES = 400


def _limit(params, qpos, qvel):
    from jointlimit.mjx import limit

    return limit(params, qpos, qvel)


_LIMIT = jax.jit(_limit)  # one jitted function: tests of the same shapes share a compilation


@pytest.fixture(scope="module")
def chain():
    model = mujoco.MjModel.from_xml_string(ball_chain_xml(len(LIMITS)))
    rng = np.random.default_rng(11)
    neutral = {"b0": quat.normalize(rng.normal(size=4) + [2, 0, 0, 0]), "b1": quat.identity()}
    limb = {"b0": LIMITS["b0"].axis, "b1": LIMITS["b1"].axis}
    limits = JointLimits(model, LIMITS, limb_axis=limb, neutral=neutral, engine="numba")
    return model, limits


def _states(limits, n: int, seed: int):
    """Per joint: a quarter inside (swings and twists at 80% of the ranges), a quarter
    beyond (half of it only by the twist), half uniformly random orientations; both
    hemispheres."""
    rng = np.random.default_rng(seed)
    m = limits.model
    qpos = rng.normal(size=(n, m.nq))
    qvel = rng.normal(size=(n, m.nv))
    for i, jl in enumerate(limits.joints):
        lim = jl.limiter
        a, b = np.deg2rad(lim.swing_deg)
        lo, hi = np.deg2rad(lim.twist_deg)
        k = n // 4
        g = rng.uniform(0, 2 * np.pi, 2 * k)
        h = k // 2  # of those beyond: half only by their twist
        r = np.concatenate([rng.uniform(0, 0.8, k + h), rng.uniform(1.0, 1.0 + 0.5 / a, k - h)])
        ph = rng.uniform(lo, hi, 2 * k) * np.where(np.arange(2 * k) < k, 0.8, 1.0)
        ph[k:] += rng.choice([-1.0, 1.0], k) * rng.uniform(0.05, 0.5, k)
        from jointlimit.geometry.swingtwist import from_swing_twist_angles

        inner = from_swing_twist_angles(
            r * a * np.cos(g), r * b * np.sin(g), ph, lim.axis, lim.swing_axis
        )
        other = quat.normalize(rng.normal(size=(n - 2 * k, 4)))
        q = np.concatenate([jl.from_map(inner), other])
        q *= rng.choice([-1.0, 1.0], size=(n, 1))
        qpos[:, 1 + 4 * i : 5 + 4 * i] = q
    return qpos, qvel


def _rim_free(limits, qn, moved):
    """Where the engine's answer has its swing strictly inside the ellipse (a twist
    end: the closed form, no search)."""
    out = np.zeros_like(moved)
    for i, jl in enumerate(limits.joints):
        lim = jl.limiter
        s1, s2, _ = lim.angles(jl.to_map(qn[:, 1 + 4 * i : 5 + 4 * i]))
        e = (s1 / lim.swing_deg[0]) ** 2 + (s2 / lim.swing_deg[1]) ** 2
        out[:, i] = moved[:, i] & (e < 1.0 - 1e-6)
    return out


def test_swingtwist_float64_equals_numba_engine(chain, x64):
    from jointlimit.mjx import limit_params

    _, limits = chain
    qpos, qvel = _states(limits, N_STATES, seed=1)
    qn, vn, moved = numba_answers(limits, qpos, qvel)
    qj, vj, info = _LIMIT(limit_params(limits), qpos, qvel)
    qj, vj = np.asarray(qj), np.asarray(vj)
    assert qj.dtype == np.float64
    np.testing.assert_array_equal(np.asarray(info["moved"]), moved)
    assert moved.any(axis=0).all() and (~moved).any(axis=0).all()
    assert not np.asarray(info["failed"]).any()
    # valid joints and everything else bit for bit
    np.testing.assert_array_equal(qj[:, 0], qpos[:, 0])
    for i in range(len(LIMITS)):
        keep = ~moved[:, i]
        np.testing.assert_array_equal(
            qj[keep, 1 + 4 * i : 5 + 4 * i], qpos[keep, 1 + 4 * i : 5 + 4 * i]
        )
        np.testing.assert_array_equal(
            vj[keep, 1 + 3 * i : 4 + 3 * i], qvel[keep, 1 + 3 * i : 4 + 3 * i]
        )
    # a twist end with the swing inside: closed form, equal to rounding
    ends = _rim_free(limits, qn, moved)
    assert ends.sum() > 20
    for i in range(len(LIMITS)):
        sel = ends[:, i]
        np.testing.assert_allclose(
            qj[sel, 1 + 4 * i : 5 + 4 * i], qn[sel, 1 + 4 * i : 5 + 4 * i], atol=1e-12
        )
    # a rim point: the golden section alone leaves it ~1e-8 off (its last steps compare
    # values below their rounding, and XLA fuses multiply-adds that numba rounds twice);
    # both engines then bisect on the sign of the rim slope, which is good to rounding
    np.testing.assert_allclose(qj, qn, rtol=0, atol=1e-10)
    np.testing.assert_allclose(vj, vn, rtol=0, atol=2e-6)
    for i, jl in enumerate(limits.joints):
        qa = 1 + 4 * i
        q0 = quat.normalize(qpos[:, qa : qa + 4])
        dj = quat.geodesic_angle(q0, qj[:, qa : qa + 4])
        dn = quat.geodesic_angle(q0, qn[:, qa : qa + 4])
        np.testing.assert_allclose(dj, dn, rtol=0, atol=1e-12)
        assert jl.limiter.is_valid(jl.to_map(quat.normalize(qj[:, qa : qa + 4]))).all()
        # the corrections' size as info reports it
        ang = np.asarray(info["correction_deg"])[:, i]
        np.testing.assert_allclose(ang, np.where(moved[:, i], np.rad2deg(dn), 0.0), atol=1e-8)


def test_swingtwist_searches_only_the_joints_outside(chain, x64):
    """A batch with few joints outside searches them alone (gathered into a smaller
    buffer), one with none searches nothing: the same answers as the engine."""
    from jointlimit.mjx import limit_params

    _, limits = chain
    qpos, qvel = _states(limits, N_STATES, seed=5)
    inside = ~numba_answers(limits, qpos, qvel)[2]
    keep = np.flatnonzero(inside.all(axis=1))
    assert len(keep) > 60
    rows = np.resize(keep, N_STATES)  # valid states only, repeated
    none = qpos[rows]
    few = none.copy()
    few[::80] = qpos[~inside.all(axis=1)][:5]  # 5 outside, spread over the batch
    params = limit_params(limits)
    run = _LIMIT  # the shape of the float64 test: its compilation is reused
    for q, v in ((few, qvel), (none, qvel)):
        qn, vn, moved = numba_answers(limits, q, v)
        qj, vj, info = run(params, q, v)
        np.testing.assert_array_equal(np.asarray(info["moved"]), moved)
        np.testing.assert_allclose(np.asarray(qj), qn, rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(vj), vn, rtol=0, atol=2e-6)
    assert moved.sum() == 0 and np.array_equal(np.asarray(qj), none)


def test_swingtwist_float32_equals_numba_engine(chain):
    _, limits = chain
    qpos, qvel = _states(limits, 400, seed=2)
    qpos, qvel, qn, vn, moved, qj, vj, info = float32_answers(limits, qpos, qvel)
    jmoved = np.asarray(info["moved"])
    assert not (jmoved & ~moved).any()
    ang = np.stack(
        [
            np.rad2deg(
                quat.geodesic_angle(qpos[:, 1 + 4 * i : 5 + 4 * i], qn[:, 1 + 4 * i : 5 + 4 * i])
            )
            for i in range(len(LIMITS))
        ],
        axis=-1,
    )
    assert jmoved[ang > 1e-3].all()
    # float32's golden section alone is good to ~2e-4 on the rim: the refinement by the
    # derivative's sign brings the rim points to float32 rounding
    np.testing.assert_allclose(qj, qn, rtol=0, atol=1e-5)
    for i in range(len(LIMITS)):
        keep = ~jmoved[:, i]
        np.testing.assert_array_equal(
            qj[keep, 1 + 4 * i : 5 + 4 * i], qpos[keep, 1 + 4 * i : 5 + 4 * i]
        )
        np.testing.assert_array_equal(
            vj[keep, 1 + 3 * i : 4 + 3 * i], qvel[keep, 1 + 3 * i : 4 + 3 * i]
        )
    np.testing.assert_allclose(vj[:, 0], vn[:, 0])  # the slide: not governed
    assert (jmoved == moved).mean() > 0.99


def test_circular_swingtwist_is_the_free_cone(x64):
    """A circle with the whole twist range is SwingCone(twist="free"): the JAX
    swing-twist path (a rim search) and the JAX cone (closed form) agree."""
    from jointlimit.mjx import limit, limit_params

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    st = JointLimits(model, SwingTwistLimit((35.0, 35.0)), engine="numba")
    cone = JointLimits(model, SwingCone(35.0, twist="free"), engine="numba")
    rng = np.random.default_rng(3)
    qpos = np.tile(model.qpos0, (200, 1))
    qpos[:, :4] = quat.normalize(rng.normal(size=(200, 4)))
    qvel = rng.normal(size=(200, model.nv))
    qs, vs, i_s = jax.jit(limit)(limit_params(st), qpos, qvel)
    qc, vc, i_c = jax.jit(limit)(limit_params(cone), qpos, qvel)
    np.testing.assert_array_equal(np.asarray(i_s["moved"]), np.asarray(i_c["moved"]))
    assert np.asarray(i_s["moved"]).mean() > 0.5
    np.testing.assert_allclose(np.asarray(qs), np.asarray(qc), atol=1e-7)
    np.testing.assert_allclose(np.asarray(vs), np.asarray(vc), atol=1e-6)


def test_per_world_swingtwist_limits(x64):
    """stack_params over swing-twist limits of different ranges, vmapped: each world
    equals the numba engine with its own limit."""
    from jointlimit.mjx import limit, limit_params, stack_params

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    lims = [
        SwingTwistLimit((20.0, 40.0), (-10.0, 10.0)),
        SwingTwistLimit((45.0, 30.0), (-90.0, 30.0)),
        SwingTwistLimit((60.0, 60.0), (-180.0, 180.0)),
    ]
    limits = [JointLimits(model, lim, engine="numba") for lim in lims]
    rng = np.random.default_rng(4)
    qpos = np.tile(model.qpos0, (3, 5, 1))
    qpos[:, :, :4] = quat.normalize(rng.normal(size=(3, 5, 4)))
    qvel = rng.normal(size=(3, 5, model.nv))
    stacked = stack_params([limit_params(lim) for lim in limits])
    qj, vj, info = jax.jit(jax.vmap(limit))(stacked, qpos, qvel)
    for w, lim in enumerate(limits):
        qn, vn, moved = numba_answers(lim, qpos[w], qvel[w])
        np.testing.assert_array_equal(np.asarray(info["moved"])[w], moved)
        np.testing.assert_allclose(np.asarray(qj)[w], qn, rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(vj)[w], vn, atol=2e-6)
    # the same states under another world's limit come out differently
    assert not np.allclose(np.asarray(qj)[0], np.asarray(qj)[1])


def _batched(mjx, model, qpos, qvel):
    d0 = mjx.make_data(mjx.put_model(model))
    n = len(qpos)
    data = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), d0)
    return data.replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32))


def test_limited_step_per_world_and_forward():
    """One MJX step of three arms, each with its own cone (per_world=True) and
    forward=True: each world equals the numba engine with its own cone applied to the
    unlimited step's state, and the derived body orientations are those of the corrected
    state (MuJoCo's mj_kinematics), not of the uncorrected one."""
    from jointlimit.mjx import (
        MJXLimitError,
        limit_params,
        limited_step,
        stack_params,
        unlimited_step,
    )

    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    halves = [30.0, 45.0, 60.0]
    limits = [JointLimits(model, SwingCone(h, twist="free"), engine="numba") for h in halves]
    jl = limits[0].joints[0]
    rng = np.random.default_rng(6)
    axes = np.cross(rng.normal(size=(3, 3)), [0.0, 0.0, 1.0])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    qpos = np.tile(model.qpos0, (3, 1))
    qpos[:, :4] = quat.multiply(jl.neutral, quat.from_axis_angle(axes, np.deg2rad(50.0)))
    qvel = np.zeros((3, model.nv))
    qvel[:, :3] = 2.0 * axes  # swinging outward: beyond 30 and 45, inside 60 after a step
    data = _batched(mjx, model, qpos, qvel)
    stacked = stack_params([limit_params(lim) for lim in limits])
    free = unlimited_step(model)
    step = limited_step(model, stacked, per_world=True, forward=True)
    both = jax.jit(lambda d: (free(d), step(d)))
    # params stacked for three worlds against data of two: one clear error at trace time
    with pytest.raises(MJXLimitError, match="stacked for 3 worlds; the data holds 2"):
        step(_batched(mjx, model, qpos[:2], qvel[:2]))
    pre, (post, info) = both(data)
    moved = np.asarray(info["moved"])[:, 0]
    assert moved.tolist() == [True, True, False]
    pre_q = np.asarray(pre.qpos, np.float64)
    pre_v = np.asarray(pre.qvel, np.float64)
    for w, lim in enumerate(limits):
        qn, vn, m = numba_answers(lim, pre_q[w : w + 1], pre_v[w : w + 1])
        assert bool(m[0, 0]) == moved[w]
        np.testing.assert_allclose(np.asarray(post.qpos)[w], qn[0], atol=1e-5)
        np.testing.assert_allclose(np.asarray(post.qvel)[w], vn[0], atol=1e-4)
    # forward=True: xquat describes the corrected state
    md = mujoco.MjData(model)
    for w in range(3):
        md.qpos[:] = np.asarray(post.qpos, np.float64)[w]
        mujoco.mj_kinematics(model, md)
        np.testing.assert_allclose(np.asarray(post.xquat)[w], md.xquat, atol=1e-5)
        if moved[w]:  # without forward, a step's xquat is another state's
            assert np.abs(np.asarray(pre.xquat)[w] - md.xquat).max() > 1e-3


def test_the_half_turn_from_a_zero_width_twist_range_is_corrected_on_jax(x64):
    """``(0, 0, 0, +-1)`` with the twist range ``[0, 0]``: the shared interior candidate
    gave the zero quaternion there, and the pose was taken for valid (as in the NumPy
    path, tests/test_swingtwist.py). A joint whose frame is the limiter's keeps it exact."""
    from jointlimit.mjx import limit, limit_params

    xml = """<mujoco><worldbody><body pos="0 0 1"><joint name="j" type="ball"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.3" size="0.04" mass="1"/></body>
      </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    lim = SwingTwistLimit((45.0, 30.0), (0.0, 0.0))
    limits = JointLimits(model, {"j": lim}, engine="numba")
    qpos = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, -1.0]])
    assert np.array_equal(limits.joints[0].to_map(qpos), qpos)
    out, _, info = limit(limit_params(limits), jnp.asarray(qpos), jnp.zeros((2, 3)))
    out = np.asarray(out)
    assert np.all(np.asarray(info["moved"])) and not np.any(np.asarray(info["failed"]))
    assert np.all(lim.is_valid(out))
    np.testing.assert_allclose(np.degrees(quat.geodesic_angle(qpos, out)), 180.0, atol=1e-9)


def test_float32_leaves_valid_rim_joints_alone():
    """Joints on the swing-twist limit's rim that the limit holds (the numba engine leaves
    them alone), rounded to float32, could test a rounding outside in float32, and the
    float32 rim search then moved them 0.05 degrees, to points outside. Within float32's
    rounding of the rim a joint counts as inside: every float64-valid rim joint comes
    back bit for bit, the two found by a search among them included. And a map judged by
    its threshold leaves a float64-valid joint at its threshold alone alike."""
    from jointlimit.mjx import limit, limit_params
    from jointlimit.som.limiter import SOMLimiter
    from jointlimit.som.maps import default_map_path, load_map
    from jointlimit.som.output import OutputSpec

    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint name="j" type="ball"/><geom size=".05" mass="1"/>'
        "</body></worldbody></mujoco>"
    )
    lim = SwingTwistLimit((60.0, 25.0), (-30.0, 45.0), axis=(0.0, 0.0, -1.0))
    limits = JointLimits(model, lim, limb_axis=(0.0, 0.0, -1.0), engine="numba")
    rng = np.random.default_rng(3)
    rim = lim.correct(quat.normalize(rng.normal(size=(4000, 4))))
    found = [  # (a search near the rim found these two float32 numbers)
        [0.8615167140960693, 0.48853009939193726, -0.0887175053358078, 0.1060965284705162],
        [0.8266037702560425, 0.4701392352581024, 0.1663941740989685, -0.2607840299606323],
    ]
    q = np.concatenate([found, rim]).astype(np.float32)
    qv = np.zeros((len(q), model.nv), np.float32)
    moved = limits.apply_batch(q.astype(np.float64), qv.astype(np.float64))[:, 0]
    assert (~moved).sum() > 1000 and not moved[:2].any()
    qj, vj, info = jax.jit(limit)(limit_params(limits), q, qv)
    assert not np.asarray(info["moved"])[~moved, 0].any()
    np.testing.assert_array_equal(np.asarray(qj)[~moved], q[~moved])
    # the map: a float64-valid joint within float32's rounding of the threshold
    som = load_map(default_map_path())
    mlim = SOMLimiter(som, OutputSpec("weighted", 3), mode="bisect", twist="free", boundary=False)
    mlimits = JointLimits(model, mlim, limb_axis=(0.0, 0.0, 1.0), engine="numba")
    qm = np.array([[-0.050767865031957626, -0.19265256822109222, 0.3297804594039917,
                    0.9227960109710693]], np.float32)  # fmt: skip
    assert not mlimits.apply_batch(qm.astype(np.float64), np.zeros((1, model.nv)))[0, 0]
    qj, _, info = jax.jit(limit)(limit_params(mlimits), qm, np.zeros((1, model.nv), np.float32))
    assert not bool(info["moved"][0, 0])
    np.testing.assert_array_equal(np.asarray(qj), qm)
