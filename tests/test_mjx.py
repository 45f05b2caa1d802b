"""jointlimit.mjx: the JAX limiters against the numba engine, and the limited MJX step.

The reference is ``JointLimits(model, limits, engine="numba").apply_batch`` on the same
states. One model carries seven ball joints, each with another limiter (both cone twist
modes; maps in modes target / threshold / bisect, twist zero and free, several output
methods) and its own frame, so that one compilation covers every case.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys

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
from jointlimit.som.boundary import T_NF, T_PLANES  # noqa: E402
from jointlimit.som.limiter import SOMLimiter  # noqa: E402
from jointlimit.som.maps import default_map_path, load_map, models_dir  # noqa: E402
from jointlimit.som.output import OutputSpec  # noqa: E402

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from mjx_for_tests import ball_chain_xml, float32_answers, numba_answers
except ImportError:  # tests/ imported as a package
    from tests.mjx_for_tests import ball_chain_xml, float32_answers, numba_answers

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from models_for_tests import SWAPPED_ARM_XML
except ImportError:  # tests/ imported as a package
    from tests.models_for_tests import SWAPPED_ARM_XML

N_BALLS = 7


def _map(som, spec, **kw):
    """A map limiter judged by its threshold (the learned boundary's cases:
    tests/test_mjx_boundary.py)."""
    return SOMLimiter(som, spec, boundary=False, **kw)


@pytest.fixture(scope="module")
def som():
    return load_map(default_map_path())


@pytest.fixture(scope="module")
def chain(som):
    """``(model, limits)``: seven governed joints, each with its own limiter and frame."""
    model = mujoco.MjModel.from_xml_string(ball_chain_xml(N_BALLS))
    geo = OutputSpec()  # geometric, topological, 2 runner-ups
    lims = {
        "b0": SwingCone(45.0),
        "b1": SwingCone(60.0, axis=(1.0, 0.0, 0.0), twist="free"),
        "b2": _map(som, OutputSpec("discrete"), mode="threshold"),
        "b3": _map(som, OutputSpec(geometric="bounded"), mode="threshold", twist="free"),
        "b4": _map(som, OutputSpec("weighted", 2), mode="bisect"),
        "b5": _map(som, geo, mode="bisect", twist="free"),
        "b6": _map(som, OutputSpec("average", 3), mode="target"),
    }
    rng = np.random.default_rng(7)
    limb = {f"b{i}": rng.normal(size=3) for i in range(1, N_BALLS, 2)}
    neutral = {f"b{i}": quat.normalize(rng.normal(size=4) + [3, 0, 0, 0]) for i in range(N_BALLS)}
    neutral["b0"] = quat.identity()  # one joint whose map frame is the joint's
    limits = JointLimits(model, lims, limb_axis=limb, neutral=neutral, engine="numba")
    return model, limits


def _states(limits, n: int, seed: int, far: bool):
    """``(qpos, qvel)`` of ``n`` simulations: per joint, a third valid-looking (pure
    swings up to 30 degrees in the map frame), a third up to 100 degrees from the
    neutral orientation, and (``far``) a third uniformly random orientations."""
    rng = np.random.default_rng(seed)
    m = limits.model
    qpos = rng.normal(size=(n, m.nq))
    qvel = rng.normal(size=(n, m.nv))
    for jl in limits.joints:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jl.joint)
        qa = m.jnt_qposadr[j]
        axis = np.asarray(getattr(jl.limiter, "axis", (0, 0, 1)), dtype=float)
        k = n // 3
        # pure swings in the map frame, taken to the joint's frame
        perp = np.cross(rng.normal(size=(k, 3)), axis)
        swing = quat.from_axis_angle(perp, rng.uniform(0, np.deg2rad(30), k))
        near = quat.from_axis_angle(rng.normal(size=(k, 3)), rng.uniform(0, np.deg2rad(100), k))
        rest = n - 2 * k
        if far:
            other = quat.normalize(rng.normal(size=(rest, 4)))
        else:
            other = quat.from_axis_angle(
                rng.normal(size=(rest, 3)), rng.uniform(0, np.deg2rad(60), rest)
            )
        q = np.concatenate([jl.from_map(swing), quat.multiply(jl.neutral, near), other])
        q *= rng.choice([-1.0, 1.0], size=(n, 1))  # both hemispheres
        qpos[:, qa : qa + 4] = q
    return qpos, qvel


def _limb_off_neutral_deg(limits, qpos):
    """Per simulation and joint, the angle (degrees) of the limb from its neutral
    direction at orientations ``qpos``."""
    m = limits.model
    out = []
    for jl in limits.joints:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jl.joint)
        qa = m.jnt_qposadr[j]
        out.append(jl.swing_deg(quat.normalize(qpos[:, qa : qa + 4])))
    return np.stack(out, axis=-1)


def test_float64_equals_numba_engine(chain, x64):
    from jointlimit.mjx import limit, limit_params

    _, limits = chain
    qpos, qvel = _states(limits, 300, seed=1, far=True)
    qn, vn, moved = numba_answers(limits, qpos, qvel)
    params = limit_params(limits)
    qj, vj, info = jax.jit(limit)(params, qpos, qvel)
    qj, vj = np.asarray(qj), np.asarray(vj)
    assert qj.dtype == np.float64
    np.testing.assert_array_equal(np.asarray(info["moved"]), moved)
    # every joint saw corrections and valid states
    assert moved.any(axis=0).all()
    assert (~moved).any(axis=0)[:-1].all()  # b6 (mode target) moves everything
    np.testing.assert_allclose(qj, qn, rtol=0, atol=1e-10)
    np.testing.assert_allclose(vj, vn, rtol=0, atol=1e-10)
    # unmoved joints (and everything that is not a governed joint) bit for bit
    np.testing.assert_array_equal(qj[:, 0], qpos[:, 0])
    np.testing.assert_array_equal(vj[:, 0], qvel[:, 0])
    for i in range(N_BALLS):
        qa, va = 1 + 4 * i, 1 + 3 * i
        keep = ~moved[:, i]
        assert limits.joints[i].joint == f"b{i}"
        np.testing.assert_array_equal(qj[keep, qa : qa + 4], qpos[keep, qa : qa + 4])
        np.testing.assert_array_equal(vj[keep, va : va + 3], qvel[keep, va : va + 3])
    assert not np.asarray(info["failed"]).any()
    # the corrections' size as info reports it: the geodesic angle moved
    ang = np.asarray(info["correction_deg"])
    for i in range(N_BALLS):
        qa = 1 + 4 * i
        ref = np.rad2deg(
            quat.geodesic_angle(quat.normalize(qpos[:, qa : qa + 4]), qn[:, qa : qa + 4])
        )
        np.testing.assert_allclose(ang[:, i], np.where(moved[:, i], ref, 0.0), atol=1e-8)


def test_float32_equals_numba_engine(chain):
    _, limits = chain
    qpos, qvel = _states(limits, 300, seed=2, far=False)
    # both engines see the same (float32) numbers
    qpos, qvel, qn, vn, moved, qj, vj, info = float32_answers(limits, qpos, qvel)
    jmoved = np.asarray(info["moved"])
    # What the engine leaves alone, so does JAX; what the engine moves by more than
    # float32 can resolve (the cone's 5e-4 degree floor), JAX moves too.
    assert not (jmoved & ~moved).any()
    ang = np.stack(
        [
            np.rad2deg(
                quat.geodesic_angle(qpos[:, 1 + 4 * i : 5 + 4 * i], qn[:, 1 + 4 * i : 5 + 4 * i])
            )
            for i in range(N_BALLS)
        ],
        axis=-1,
    )
    assert jmoved[ang > 1e-3].all()
    np.testing.assert_allclose(qj, qn, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(qj[:, 0], qpos[:, 0])
    # Velocities: the outward direction is undefined at the neutral direction itself, so
    # near it float32 rounding turns it by ~eps / sin(angle); 10 degrees off it, 1e-5.
    off = _limb_off_neutral_deg(limits, qn)
    for i in range(N_BALLS):
        qa, va = 1 + 4 * i, 1 + 3 * i
        keep = ~jmoved[:, i]  # bit for bit
        np.testing.assert_array_equal(vj[keep, va : va + 3], qvel[keep, va : va + 3])
        np.testing.assert_array_equal(qj[keep, qa : qa + 4], qpos[keep, qa : qa + 4])
        both = jmoved[:, i]
        well = both & (off[:, i] > 10.0)
        np.testing.assert_allclose(vj[well, va : va + 3], vn[well, va : va + 3], atol=1e-5)
        np.testing.assert_allclose(vj[both, va : va + 3], vn[both, va : va + 3], atol=1e-3)
    assert (jmoved & (off > 10.0)).sum() > 100
    assert (jmoved == moved).mean() > 0.99


def test_pruned_search_falls_back_exactly(som, x64):
    """A ball too small for inputs far outside: with exact=True the halvings search the
    whole map and still equal the engine; exact=False says where it could not be sure."""
    from jointlimit.mjx import limit, limit_params

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    limits = JointLimits(model, _map(som, OutputSpec(), mode="bisect"), engine="numba")
    qpos, qvel = _states(limits, 120, seed=3, far=True)
    qn, vn, moved = numba_answers(limits, qpos, qvel)
    small = limit_params(limits, candidates=4)
    qj, vj, info = jax.jit(limit)(small, qpos, qvel)
    assert not np.asarray(info["exact"]).all()
    np.testing.assert_allclose(np.asarray(qj), qn, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(vj), vn, rtol=0, atol=1e-10)
    loose = limit_params(limits, candidates=4, exact=False)
    ql, _, info_l = jax.jit(limit)(loose, qpos, qvel)
    sure = np.asarray(info_l["exact"])[:, 0]
    assert sure.sum() > 40
    np.testing.assert_allclose(np.asarray(ql)[sure], qn[sure], rtol=0, atol=1e-10)


def test_vmap_and_per_world_params(x64):
    from jointlimit.mjx import limit, limit_params, stack_params

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    halves = [30.0, 45.0, 60.0]
    limits = [JointLimits(model, SwingCone(h, twist="free"), engine="numba") for h in halves]
    rng = np.random.default_rng(4)
    qpos = np.tile(model.qpos0, (3, 1))
    # 50 degree swings of the limb (its axis is -z in the child frame) from neutral
    axes = np.cross(rng.normal(size=(3, 3)), [0.0, 0.0, 1.0])
    qpos[:, :4] = quat.multiply(
        limits[0].joints[0].neutral, quat.from_axis_angle(axes, np.deg2rad(50.0))
    )
    qvel = rng.normal(size=(3, model.nv))
    stacked = stack_params([limit_params(lim) for lim in limits])
    qj, vj, info = jax.jit(jax.vmap(limit))(stacked, qpos, qvel)
    for w, lim in enumerate(limits):
        qn, vn, moved = numba_answers(lim, qpos[w : w + 1], qvel[w : w + 1])
        np.testing.assert_allclose(np.asarray(qj)[w], qn[0], atol=1e-10)
        np.testing.assert_allclose(np.asarray(vj)[w], vn[0], atol=1e-10)
        assert bool(np.asarray(info["moved"])[w, 0]) == bool(moved[0, 0])
    # 50 degrees of rotation: outside 30 and 45, inside 60
    assert np.asarray(info["moved"])[:, 0].tolist() == [True, True, False]
    # vmap over states with shared params is the batch call
    p = limit_params(limits[1])
    qa, va, _ = jax.jit(jax.vmap(limit, in_axes=(None, 0, 0)))(p, qpos, qvel)
    qb, vb, _ = jax.jit(limit)(p, qpos, qvel)
    np.testing.assert_array_equal(np.asarray(qa), np.asarray(qb))
    np.testing.assert_array_equal(np.asarray(va), np.asarray(vb))


def test_bad_states_leave_their_world_alone():
    from jointlimit.mjx import limit, limit_params

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    limits = JointLimits(model, SwingCone(45.0))
    qpos = np.tile(model.qpos0, (3, 1)).astype(np.float32)
    qpos[:, :4] = [0.0, 1.0, 0.0, 0.0]  # a half turn: far outside
    qpos[1, :4] = np.nan
    qpos[2, :4] = 0.0
    qvel = np.ones((3, model.nv), np.float32)
    qj, vj, info = jax.jit(limit)(limit_params(limits), qpos, qvel)
    assert np.asarray(info["failed"]).tolist() == [False, True, True]
    assert np.asarray(info["moved"])[:, 0].tolist() == [True, False, False]
    np.testing.assert_array_equal(np.asarray(qj)[1:], qpos[1:])
    np.testing.assert_array_equal(np.asarray(vj)[1:], qvel[1:])


def test_a_huge_finite_rate_is_flagged_not_turned_into_nan(x64):
    """A corrected joint's finite but huge angular velocity (3e38 in float32, 1.7e308 and
    1e101 in float64) came back NaN with ``failed`` False: the clip's products overflow.
    It is flagged and its world left alone, as the numba engine refuses it (MAX_RATE),
    and a rate just under the cap is clipped to finite numbers."""
    from jointlimit.mjx import limit, limit_params

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    limits = JointLimits(model, SwingCone(45.0))
    for dt, rates in ((np.float32, [3e38, 1.0]), (np.float64, [1.7e308, 1e101, 1e99])):
        jax.config.update("jax_enable_x64", dt is np.float64)
        n = len(rates)
        qpos = np.tile(model.qpos0, (n, 1)).astype(dt)
        qpos[:, :4] = [0.0, 1.0, 0.0, 0.0]  # a half turn: far outside
        qvel = np.zeros((n, model.nv), dt)
        qvel[:, :3] = np.array(rates, dt)[:, None] * np.array([1.0, 1.0, -1.0], dt)
        qj, vj, info = jax.jit(limit)(limit_params(limits), qpos, qvel)
        flagged = [r > 1e100 for r in rates] if dt is np.float64 else [True, False]
        assert np.asarray(info["failed"]).tolist() == flagged, dt
        assert np.isfinite(np.asarray(vj)).all(), dt
        bad = np.array(flagged)
        np.testing.assert_array_equal(np.asarray(qj)[bad], qpos[bad])
        np.testing.assert_array_equal(np.asarray(vj)[bad], qvel[bad])


def test_input_errors(chain):
    from jointlimit import Error
    from jointlimit.mjx import MJXLimitError, limit, limit_params, stack_params

    model, limits = chain
    with pytest.raises(MJXLimitError, match="JointLimits"):
        limit_params(object())
    with pytest.raises(MJXLimitError, match="candidates"):
        limit_params(limits, candidates=0)
    params = limit_params(limits)
    with pytest.raises(MJXLimitError, match="qpos must have shape"):
        limit(params, np.zeros((2, model.nq + 1)), np.zeros((2, model.nv)))
    with pytest.raises(MJXLimitError, match="qvel must have shape"):
        limit(params, np.zeros((2, model.nq)), np.zeros((3, model.nv)))
    with pytest.raises(MJXLimitError, match="LimitParams"):
        limit({}, np.zeros(model.nq), np.zeros(model.nv))
    import jax.numpy as jnp

    for half in (jnp.float16, jnp.bfloat16):  # bfloat16 left a corrected joint 0.05° out
        with pytest.raises(MJXLimitError, match="qpos must hold float32 or float64"):
            limit(params, jnp.zeros(model.nq, half), np.zeros(model.nv))
    arm = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    with pytest.raises(MJXLimitError, match="structure"):
        stack_params(
            [
                limit_params(JointLimits(arm, SwingCone())),
                limit_params(JointLimits(arm, SwingCone(twist="free"))),
            ]
        )
    # params stacked for worlds outside vmap: a broadcasting TypeError from inside
    stacked = stack_params([params] * 3)
    with pytest.raises(MJXLimitError, match="carry a world axis"):
        limit(stacked, np.zeros((3, model.nq)), np.zeros((3, model.nv)))
    with pytest.raises(MJXLimitError, match="carry a world axis"):
        limit(stack_params([params]), np.zeros(model.nq), np.zeros(model.nv))
    assert issubclass(MJXLimitError, Error)

    class Custom:  # a Limiter the compiled engines do not know
        def correct(self, q):
            return q

        def is_valid(self, q):
            return np.ones(np.shape(q)[:-1], bool)

        def violation(self, q):
            return np.zeros(np.shape(q)[:-1])

    with pytest.raises(MJXLimitError, match="Custom"):
        limit_params(JointLimits(arm, Custom(), engine="python"))
    # a map judged by its learned boundary (the default map's default) now runs
    # (its equality with the engine: tests/test_mjx_boundary.py)
    som = load_map(default_map_path())
    assert som.boundary is not None
    judged = limit_params(JointLimits(arm, SOMLimiter(som))).joints[0]
    assert judged.judge == "boundary"
    # the table with the facets its pieces use (the rest of FMAX is zero)
    used = T_PLANES + 4 * int(som.boundary.table[:, T_NF].max())
    assert judged.bnd.shape == (len(som.weights), used)
    np.testing.assert_allclose(judged.bnd, som.boundary.table[:, :used], rtol=0, atol=1e-6)
    assert not som.boundary.table[:, used:].any()
    assert judged.plist.shape[0] == judged.pradius.shape[0] == len(som.weights)
    assert limit_params(JointLimits(arm, _map(som, OutputSpec()))).joints[0].judge == "threshold"


def test_hand_edited_params_are_checked(chain):
    """A LimitParams edited by hand (dataclasses.replace) with a kind, mode or judge the
    limit does not know, or a column address past the state, is refused at trace time
    (JAX clamps an index past the end: another joint's columns would be read)."""
    import dataclasses

    from jointlimit.mjx import MJXLimitError, limit, limit_params
    from jointlimit.mjx.limits import params_problem

    model, limits = chain
    params = limit_params(limits)
    assert params_problem(params) is None
    qpos, qvel = np.tile(model.qpos0, (2, 1)), np.zeros((2, model.nv))
    jp = params.joints[0]
    two = params.joints[1] if len(params.joints) > 1 else None

    def edited(**kw):
        joints = (dataclasses.replace(jp, **kw),) + params.joints[1:]
        return dataclasses.replace(params, joints=joints)

    cases = [
        (edited(kind="banana"), "kind must be one of cone, swingtwist, map"),
        (edited(mode="nearest"), "mode must be one of"),
        (edited(judge="vibes"), "judge must be one of"),
        (edited(twist="half"), "twist must be one of"),
        (edited(qadr=model.nq - 3), "qadr .* leaves no room"),
        (edited(vadr=-1), "vadr -1 leaves no room"),
        (edited(qadr=1.5), "qadr must be an integer"),
        (edited(steps=-2), "steps must be a non-negative integer"),
        (edited(p=jnp.zeros(3)), r"p must have shape \(4,\); got shape \(3,\)"),
        (dataclasses.replace(params, nq=True), "nq must be a non-negative integer"),
        (dataclasses.replace(params, joints=[jp]), "joints must be a tuple"),
        (dataclasses.replace(params, joints=(jp, "x")), r"joints\[1\] must be a JointParams"),
    ]
    if two is not None:
        cases.append((edited(qadr=two.qadr), "share qpos columns"))
    for bad, message in cases:
        with pytest.raises(MJXLimitError, match=message):
            limit(bad, qpos, qvel)
        if all(isinstance(j, type(jp)) for j in bad.joints):  # (a str leaf: JAX's own error)
            with pytest.raises(MJXLimitError, match="make them with limit_params"):
                jax.jit(limit)(bad, qpos, qvel)
    limit(params, qpos, qvel)  # the untouched ones still run


def test_hand_edited_leaves_of_every_kind_are_checked():
    """Each kind's leaves are held to the shapes limit_params gives them: a swing-twist
    ``st`` of 4 numbers was taken (JAX clamps the indices past it: another answer), a
    map's weights of width 3, another kind's params relabelled ``map`` or a map's spec
    removed ended in raw JAX or Python errors."""
    import dataclasses

    from jointlimit.mjx import MJXLimitError, limit, limit_params

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    som = load_map(default_map_path())
    made = {
        "cone": limit_params(JointLimits(model, SwingCone(45.0))),
        "swingtwist": limit_params(JointLimits(model, SwingTwistLimit((30.0, 20.0), (-10, 10)))),
        "map": limit_params(JointLimits(model, SOMLimiter(som, boundary=False))),
        "boundary": limit_params(JointLimits(model, SOMLimiter(som))),
    }
    qpos, qvel = np.tile(model.qpos0, (2, 1)), np.zeros((2, model.nv))

    def edited(which, **kw):
        p = made[which]
        return dataclasses.replace(p, joints=(dataclasses.replace(p.joints[0], **kw),))

    st, bnd = made["swingtwist"].joints[0].st, made["boundary"].joints[0].bnd
    cases = [
        (edited("swingtwist", st=st[:4]), r"st must have shape \(8,\); got shape \(4,\)"),
        (edited("swingtwist", basis=jnp.eye(2)), r"basis must have shape \(3, 3\)"),
        (edited("cone", half=jnp.zeros(2)), r"half must have shape \(\)"),
        (edited("map", weights=jnp.zeros((625, 3))), r"weights must have shape \(K, 4\)"),
        (edited("map", radius=jnp.zeros(624)), r"radius must have shape \(K,\)"),
        (edited("cone", kind="map"), "spec must be an OutputSpec; got NoneType"),
        (edited("map", spec=None), "spec must be an OutputSpec; got NoneType"),
        (edited("boundary", bnd=bnd[:10]), r"bnd must have shape \(K, any\)"),
        (edited("boundary", limb=jnp.zeros(4)), r"limb must have shape \(3,\)"),
    ]
    for bad, message in cases:
        with pytest.raises(MJXLimitError, match=message):
            limit(bad, qpos, qvel)
        with pytest.raises(MJXLimitError, match="make them with limit_params"):
            jax.jit(limit)(bad, qpos, qvel)
    for p in made.values():  # the untouched ones still run
        limit(p, qpos, qvel)


def test_check_versions():
    from jointlimit import Error
    from jointlimit.mjx import MJXUnavailableError, check_versions

    mujoco_v, mjx_v = check_versions()  # the installed pair goes together
    assert mujoco_v == mujoco.__version__
    assert check_versions("3.17.0", "4.0.1", ["mujoco>=3.17.0.dev0", "jax"]) == ("4.0.1", "3.17.0")
    with pytest.raises(MJXUnavailableError, match="older than"):
        check_versions("3.1.0", "4.0.1", [])
    with pytest.raises(MJXUnavailableError, match=r"needs mujoco>=3\.18"):
        check_versions("3.18.0", "3.17.2", ["mujoco>=3.18.0", 'warp-lang; extra == "warp"'])
    assert issubclass(MJXUnavailableError, Error) and issubclass(MJXUnavailableError, ImportError)
    # arguments of the wrong type (were raw TypeError/AttributeError)
    from jointlimit.mjx import MJXLimitError

    for args, name in (((3.17,), "mjx_version"), (("3.17", 4.0), "mujoco_version")):
        with pytest.raises(MJXLimitError, match=f"{name} must be a version string"):
            check_versions(*args)
    for requires in (5, [None], "mujoco>=3"):
        with pytest.raises(MJXLimitError, match="requires must be a list of requirement"):
            check_versions("3.17", "4.0", requires)


def test_limited_step_rollout_keeps_the_cone():
    """A scan of limited MJX steps, the arms starting at the cone's edge and swinging
    outward under large torques: the limit corrects them and every step ends inside."""
    import contextlib
    import io

    from jointlimit.mjx import MJXLimitError, limit_params, limited_step, stack_params

    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    limits = JointLimits(model, SwingCone(45.0, twist="free"))
    jl = limits.joints[0]
    worlds, steps = 4, 20
    rng = np.random.default_rng(5)
    # 44 degree swings of the limb (-z in the child frame) from neutral, moving outward
    axes = np.cross(rng.normal(size=(worlds, 3)), [0.0, 0.0, 1.0])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    qpos = np.tile(model.qpos0, (worlds, 1))
    qpos[:, :4] = quat.multiply(jl.neutral, quat.from_axis_angle(axes, np.deg2rad(44.0)))
    qvel = np.zeros((worlds, model.nv))
    qvel[:, :3] = 6.0 * axes  # rad/s about the swing axis: away from neutral
    d0 = mjx.make_data(mjx.put_model(model))
    data = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (worlds,) + x.shape), d0)
    data = data.replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32))
    ctrls = jnp.asarray(rng.uniform(-60, 60, size=(steps, worlds, model.nu)), jnp.float32)
    step = limited_step(model, limit_params(limits))

    def body(d, u):
        d, info = step(d, u)
        return d, (d.qpos, info["moved"][:, 0], info["correction_deg"][:, 0])

    _, (qs, moved, deg) = jax.jit(lambda d, u: jax.lax.scan(body, d, u))(data, ctrls)
    qs = np.asarray(qs, np.float64).reshape(steps * worlds, -1)
    excess = jl.swing_deg(quat.normalize(qs[:, :4])) - 45.0
    assert excess.max() < 1e-3  # float32
    moved, deg = np.asarray(moved), np.asarray(deg)
    assert moved.any(axis=0).all()  # every arm crossed the edge and was brought back
    assert (deg.max(axis=0) > 0.1).all()
    assert (deg[~moved] == 0.0).all()
    with pytest.raises(Exception, match="nq=5"):
        limited_step(mujoco.MjModel.from_xml_string(ball_chain_xml(2)), limit_params(limits))
    # the arm's sizes (nq 5, nv 4) with the hinge first: the ball joint is elsewhere
    swapped = mujoco.MjModel.from_xml_string(SWAPPED_ARM_XML)
    assert (swapped.nq, swapped.nv) == (model.nq, model.nv)
    with pytest.raises(MJXLimitError, match="no ball joint there"):
        limited_step(swapped, limit_params(limits))
    params = limit_params(limits)
    with pytest.raises(MJXLimitError, match="leading world axis"):
        limited_step(model, params, per_world=True)
    with pytest.raises(MJXLimitError, match="pass per_world=True"):
        limited_step(model, stack_params([params, params]))
    with pytest.raises(MJXLimitError, match="item 1 is of type int"):
        stack_params([params, 3])
    # not a list: one LimitParams, None, a number (were raw TypeErrors from list())
    for wrong, name in ((params, "LimitParams"), (None, "NoneType"), (3, "int")):
        with pytest.raises(MJXLimitError, match=f"takes a list of LimitParams .*got {name}"):
            stack_params(wrong)
    # the step's own arguments, refused at trace time (a raw TypeError or vmap's before)
    with pytest.raises(MJXLimitError, match="takes a batch of mjx.Data"):
        step(mjx.put_model(model), ctrls[0])
    with pytest.raises(MJXLimitError, match="takes a batch of mjx.Data"):
        step(mujoco.MjData(model))
    # every field is held to the model's layout (were raw errors from inside mjx.step):
    # mjx.Data of another model with the same nq and nv, and qpos alone batched
    other = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint type="slide"/><geom size=".05" mass="1"/>'
        '<body pos="0 0 -.1"><joint type="ball"/><geom size=".02" mass=".1"/></body></body>'
        "</worldbody></mujoco>"
    )
    assert (other.nq, other.nv) == (model.nq, model.nv)
    two = jax.vmap(lambda _: mjx.make_data(mjx.put_model(other)))(jnp.arange(2))
    with pytest.raises(MJXLimitError, match="fields differ|has shape"):
        step(two)
    one = mjx.make_data(mjx.put_model(model))
    half = one.replace(qpos=jnp.broadcast_to(one.qpos, (2, model.nq)))
    with pytest.raises(MJXLimitError, match=r"data\.\w+ has shape .*, expected \(2,"):
        step(half)
    with pytest.raises(MJXLimitError, match="leading world axis"):
        step(d0)
    with pytest.raises(MJXLimitError, match="ctrl must have the shape of data.ctrl"):
        step(data, ctrls[0, :1])


def test_imports_stay_lazy():
    code = (
        "import sys, jointlimit\n"
        "assert 'jointlimit.mjx' not in sys.modules and 'mujoco.mjx' not in sys.modules\n"
        "import jointlimit.mjx\n"
        "assert 'mujoco.mjx' not in sys.modules, 'jointlimit.mjx imported mujoco.mjx'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


_HINGE_PAIR = """
<mujoco>
  <worldbody>
    <body name="upper">
      <joint name="ball" type="ball"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04"/>
      <body name="arm" pos="0 0 -0.3">
        <joint name="a" type="hinge" axis="1 0 0" range="-90 90"/>
        <joint name="b" type="hinge" axis="0 1 0" range="-90 90"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_hinge_groups_are_refused_not_dropped():
    """A hinge group is never left unlimited in silence: limit_params names it."""
    from jointlimit.mjx import MJXLimitError, limit_params

    model = mujoco.MjModel.from_xml_string(_HINGE_PAIR)
    for joints in (["a+b"], ["ball", "a+b"]):
        limits = JointLimits(model, SwingCone(20.0), joints=joints)
        with pytest.raises(MJXLimitError, match="'a\\+b'.*unlimited|unlimited.*'a\\+b'"):
            limit_params(limits)
    assert limit_params(JointLimits(model, SwingCone(20.0), joints=["ball"])) is not None


@pytest.mark.parametrize("kind", ["cone", "swingtwist", "map boundary", "map threshold"])
def test_an_empty_batch_gives_empty_answers(kind):
    # (the searched limiters once divided by an empty batch's chunk size)
    from jointlimit.geometry.swingtwist import SwingTwistLimit
    from jointlimit.mjx import limit, limit_params

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    som = load_map(default_map_path())
    lim = {
        "cone": SwingCone(45.0),
        "swingtwist": SwingTwistLimit((60.0, 25.0), (-30.0, 45.0)),
        "map boundary": SOMLimiter(som, twist="free"),
        "map threshold": SOMLimiter(som, twist="free", boundary=False),
    }[kind]
    params = limit_params(JointLimits(model, lim))
    qpos, qvel, info = limit(params, jnp.zeros((0, model.nq)), jnp.zeros((0, model.nv)))
    assert qpos.shape == (0, model.nq) and qvel.shape == (0, model.nv)
    assert info["moved"].shape == (0, 1)


@pytest.mark.parametrize("mode", ["bisect", "threshold"])
def test_the_threshold_fallback_node_is_one_the_threshold_reaches(mode, x64):
    """A map whose winner can lie farther from the unit sphere than its threshold (10
    frames, tests/test_limiter.py): the fallback node is the nearest whose direction the
    threshold reaches, in JAX as in the numba engine, and every state ends valid."""
    from jointlimit.mjx import limit, limit_params

    try:  # tests/ on sys.path (pytest's default "prepend" import mode)
        from test_limiter import ONE_BALL, few_frame_map
    except ImportError:  # tests/ imported as a package
        from tests.test_limiter import ONE_BALL, few_frame_map

    lim = SOMLimiter(few_frame_map(), OutputSpec("geometric"), mode=mode)
    limits = JointLimits(mujoco.MjModel.from_xml_string(ONE_BALL), lim, engine="numba")
    rng = np.random.default_rng(4)
    qpos = quat.normalize(rng.normal(size=(300, 4)))
    qvel = rng.normal(size=(300, 3))
    qn, vn, moved = numba_answers(limits, qpos, qvel)
    assert moved.any() and lim.is_valid(qn).all()
    qj, vj, info = jax.jit(limit)(limit_params(limits), qpos, qvel)
    np.testing.assert_array_equal(np.asarray(info["moved"]), moved)
    np.testing.assert_allclose(np.asarray(qj), qn, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(vj), vn, rtol=0, atol=1e-10)


_ONE_BALL = """<mujoco><worldbody><body><joint name="b" type="ball"/>
<geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04"/></body></worldbody></mujoco>"""


@pytest.mark.parametrize("twist", ["zero", "free"])
def test_gradients_are_finite_where_nothing_is_corrected(twist):
    """At the cone's centre (the rest pose a rollout starts from) jax.grad of the
    corrected qpos was NaN, and that of info["correction_deg"] NaN at every valid
    joint: a square root's infinite slope at 0 times 0."""
    import jointlimit as jl
    from jointlimit.mjx import limit, limit_params

    m = mujoco.MjModel.from_xml_string(_ONE_BALL)
    params = limit_params(jl.JointLimits(m, jl.SwingCone(45.0, twist=twist), joints=["b"]))
    qv = jnp.zeros(m.nv)
    for q in ([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.9, 0.3, 0.1, 0.2]):
        qp = jnp.asarray(q) / jnp.linalg.norm(jnp.asarray(q))
        for out in (lambda x: limit(params, x, qv)[0].sum(),
                    lambda x: limit(params, x, qv)[2]["correction_deg"].sum()):  # fmt: skip
            g, j = jax.grad(out)(qp), jax.jacfwd(out)(qp)
            assert bool(jnp.all(jnp.isfinite(g))), (q, g)
            if q[3] != 1.0:  # (a half-turn twist: every swing equally near, no derivative)
                np.testing.assert_allclose(np.asarray(g), np.asarray(j), rtol=1e-5, atol=1e-6)


def test_params_of_another_rank_are_the_library_s_error():
    """A leaf of another rank (params stacked twice, a leaf given as a list or (4, 4))
    ended in zip()'s own ValueError inside the parameter check."""
    import dataclasses

    import jointlimit as jl
    from jointlimit.mjx import MJXLimitError, limit, limit_params, stack_params

    m = mujoco.MjModel.from_xml_string(_ONE_BALL)
    p = limit_params(jl.JointLimits(m, jl.SwingCone(45.0), joints=["b"]))
    joint = p.joints[0]
    for bad in (
        stack_params([stack_params([p, p])] * 2),
        jax.tree.map(lambda x: x[None, None], p),
        dataclasses.replace(p, joints=(dataclasses.replace(joint, p=[1.0, 0, 0, 0]),)),
        dataclasses.replace(p, joints=(dataclasses.replace(joint, p=jnp.eye(4)),)),
    ):
        with pytest.raises(MJXLimitError):
            limit(bad, jnp.asarray([[1.0, 0, 0, 0]]), jnp.zeros((1, 3)))
