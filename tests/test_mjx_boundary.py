"""jointlimit.mjx with maps judged by their learned boundary, against the numba engine.

The reference is ``JointLimits(model, limits, engine="numba").apply_batch`` on the same
states. One chain carries four ball joints with the default map (its learned boundary),
modes threshold and bisect, twist zero and free, each in its own frame, so that one
compilation per dtype covers every case. The states: pure swings (and, twist free,
swings with a twist) within 1e-9 of the boundary on either side, 0.1 to 30 degrees
outside it, far outside, whole orientations up to 60 degrees from the centre, and those
of a random-torque rollout of the arm.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("mujoco.mjx") is None, reason="mujoco-mjx is not installed"
)

jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from jointlimit.geometry import quaternion as quat  # noqa: E402
from jointlimit.runtime.attach import JointLimits  # noqa: E402
from jointlimit.som.boundary import T_NF, T_PLANES, Boundary  # noqa: E402
from jointlimit.som.limiter import SOMLimiter  # noqa: E402
from jointlimit.som.maps import default_map_path, load_map, models_dir  # noqa: E402
from jointlimit.som.output import OutputSpec  # noqa: E402

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from mjx_for_tests import ball_chain_xml, float32_answers, numba_answers
except ImportError:  # tests/ imported as a package
    from tests.mjx_for_tests import ball_chain_xml, float32_answers, numba_answers

CASES = (("threshold", "zero"), ("bisect", "zero"), ("threshold", "free"), ("bisect", "free"))
SPEC = OutputSpec("geometric", 2)


@pytest.fixture(scope="module")
def som():
    s = load_map(default_map_path())
    assert s.boundary is not None  # the shipped map carries its learned boundary
    return s


def _boundary_points(som, n, rng):
    """``(x, p)``: ``n`` pure swings outside the boundary and their corrections (points
    on the boundary), twist zero, map frame."""
    lim = SOMLimiter(som, SPEC, mode="bisect")
    axes = np.cross(rng.normal(size=(4 * n, 3)), [0.0, 0.0, 1.0])
    x = quat.from_axis_angle(axes, np.deg2rad(rng.uniform(20.0, 200.0, 4 * n)))
    x = x[~lim.is_valid(x)][:n]
    return x, lim.correct(x)


def _rotate_toward(p, u, angle):
    """``p`` turned by ``angle`` (radians, quaternion arc) toward the unit tangent ``u``."""
    return np.cos(angle)[:, None] * p + np.sin(angle)[:, None] * u


def _rollout_states(som, worlds, steps, seed):
    """Pre-limit states of a random-torque rollout of the arm limited by the numba
    engine (the default map, bisect, twist free): ``(limits, qpos, qvel)``."""
    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    lim = SOMLimiter(som, SPEC, mode="bisect", twist="free")
    limits = JointLimits(model, lim, engine="numba")
    rng = np.random.default_rng(seed)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    data = [mujoco.MjData(model) for _ in range(worlds)]
    qs, vs = [], []
    for s in range(steps):
        if s % 25 == 0:  # torques held for 25 steps (0.05 s): the arms swing out
            u = rng.uniform(lo, hi, size=(worlds, model.nu))
        for d, ui in zip(data, u, strict=True):
            d.ctrl[:] = ui
            mujoco.mj_step(model, d)
        qpos = np.stack([d.qpos.copy() for d in data])
        qvel = np.stack([d.qvel.copy() for d in data])
        if s >= 40:
            qs.append(qpos.copy())
            vs.append(qvel.copy())
        limits.apply_batch(qpos, qvel)
        for d, q, v in zip(data, qpos, qvel, strict=True):
            d.qpos[:], d.qvel[:] = q, v
    return limits, np.concatenate(qs), np.concatenate(vs)


@pytest.fixture(scope="module")
def states(som):
    """Map-frame orientations per kind, shared by the joints: pure swings near the
    boundary, beyond it, far and inside, and the arm's shoulder in a rollout (with
    twist)."""
    rng = np.random.default_rng(11)
    limits, qpos, _ = _rollout_states(som, worlds=16, steps=120, seed=14)
    rollout = limits.joints[0].to_map(quat.normalize(qpos[::4, :4]))
    x, p = _boundary_points(som, 60, rng)
    out = x - np.sum(x * p, axis=1, keepdims=True) * p  # tangent at p, away from p
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    eps = np.full(len(p), 1e-9)
    return {
        "just_outside": _rotate_toward(p, out, eps),
        "just_inside": _rotate_toward(p, out, -eps),
        # 0.1 to 30 degrees of rotation beyond the boundary point
        "outside": _rotate_toward(p, out, np.deg2rad(rng.uniform(0.1, 30.0, len(p))) / 2),
        "far": quat.normalize(rng.normal(size=(60, 4))),
        "inner": quat.from_axis_angle(
            np.cross(rng.normal(size=(60, 3)), [0.0, 0.0, 1.0]),
            np.deg2rad(rng.uniform(0.0, 30.0, 60)),
        ),
        "rollout": rollout,
        # whole orientations (twist too) up to 60 degrees from the centre: off the
        # default map's sheet, mostly one facet's move, with the arc toward the map's
        # answer crossing that facet near the projection's point
        "twisted": quat.from_axis_angle(
            rng.normal(size=(200, 3)), np.deg2rad(rng.uniform(0.0, 60.0, 200))
        ),
    }


@pytest.fixture(scope="module")
def chain(som, states):
    """``(limits, qpos, qvel, kinds)``: four governed joints (:data:`CASES`), each with
    its own frame, and states of every kind for each."""
    model = mujoco.MjModel.from_xml_string(ball_chain_xml(len(CASES)))
    lims = {f"b{i}": SOMLimiter(som, SPEC, mode=m, twist=t) for i, (m, t) in enumerate(CASES)}
    rng = np.random.default_rng(12)
    neutral = {f"b{i}": quat.normalize(rng.normal(size=4) + [3, 0, 0, 0]) for i in range(4)}
    limits = JointLimits(model, lims, neutral=neutral, engine="numba")
    kinds = np.concatenate([np.full(len(v), k) for k, v in states.items()])
    q_map = np.concatenate(list(states.values()))
    n = len(q_map)
    qpos = rng.normal(size=(n, model.nq))
    qvel = rng.normal(size=(n, model.nv))
    for i, jl in enumerate(limits.joints):
        q = q_map
        if CASES[i][1] == "free":  # a twist about the map's axis: the swing decides
            twist = quat.from_axis_angle(
                np.broadcast_to(jl.limiter.axis, (n, 3)), rng.uniform(-np.pi, np.pi, n)
            )
            q = quat.multiply(q_map, twist)
        q = jl.from_map(q) * rng.choice([-1.0, 1.0], size=(n, 1))
        qpos[:, 1 + 4 * i : 5 + 4 * i] = q
    return limits, qpos, qvel, kinds


def _check_valid_bits(qj, vj, qpos, qvel, moved):
    for i in range(len(CASES)):
        keep = ~moved[:, i]
        qa, va = 1 + 4 * i, 1 + 3 * i
        np.testing.assert_array_equal(qj[keep, qa : qa + 4], qpos[keep, qa : qa + 4])
        np.testing.assert_array_equal(vj[keep, va : va + 3], qvel[keep, va : va + 3])


def test_float64_equals_numba_engine(chain, x64):
    from jointlimit.mjx import limit, limit_params

    limits, qpos, qvel, kinds = chain
    qn, vn, moved = numba_answers(limits, qpos, qvel)
    params = limit_params(limits)
    assert all(j.judge == "boundary" for j in params.joints)
    qj, vj, info = jax.jit(limit)(params, qpos, qvel)
    qj, vj = np.asarray(qj), np.asarray(vj)
    assert qj.dtype == np.float64
    np.testing.assert_array_equal(np.asarray(info["moved"]), moved)
    # the states are what they claim: within 1e-9 on either side, and far out
    for k in ("just_outside", "outside", "far"):  # (another piece may hold some)
        assert moved[kinds == k].mean() > 0.6, k
    assert 0.05 < moved[kinds == "rollout", 3].mean() < 0.95  # (bisect, twist free)
    assert not moved[kinds == "just_inside"].any()
    # (joint b1: mode bisect, twist zero, the nearest accepted point)
    ang = np.rad2deg(quat.geodesic_angle(quat.normalize(qpos[:, 5:9]), qn[:, 5:9]))
    assert np.median(ang[kinds == "just_outside"]) < 1e-6
    # Within 1e-9 of the boundary p . x rounds to 1 for every point the state could
    # take; both engines rank by the squared chord |p - x|^2, which keeps its relative
    # precision there, so they agree to 1e-10 at those states as well.
    np.testing.assert_allclose(qj, qn, rtol=0, atol=1e-10)
    np.testing.assert_allclose(vj, vn, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(qj[:, 0], qpos[:, 0])
    _check_valid_bits(qj, vj, qpos, qvel, moved)
    assert not np.asarray(info["failed"]).any()
    assert np.asarray(info["exact"]).all()


def test_float32_equals_numba_engine(chain):
    limits, qpos, qvel, kinds = chain
    # both engines see the same (float32) numbers
    qpos, qvel, qn, vn, moved, qj, vj, info = float32_answers(limits, qpos, qvel)
    jmoved = np.asarray(info["moved"])
    # what the engine leaves alone, so does JAX (bit for bit); what the engine moves by
    # more than float32 resolves, JAX moves too
    assert not (jmoved & ~moved).any()
    _check_valid_bits(qj, vj, qpos, qvel, jmoved)
    ang = np.stack(
        [
            np.rad2deg(
                quat.geodesic_angle(qpos[:, 1 + 4 * i : 5 + 4 * i], qn[:, 1 + 4 * i : 5 + 4 * i])
            )
            for i in range(len(CASES))
        ],
        axis=-1,
    )
    bisect = np.array([m == "bisect" for m, _ in CASES])
    assert jmoved[:, bisect][ang[:, bisect] > 1e-3].all()
    # mode threshold sends an input outside to the map's answer: within float32's
    # rounding of the boundary (the states within 1e-9 of it), the engines may decide
    # differently, and JAX leaves those alone
    near = np.isin(kinds, ["just_inside", "just_outside"])
    differ = jmoved != moved
    assert near[differ.any(axis=1)].all()
    assert jmoved.sum() > 0.8 * moved.sum()
    # Every answer agrees to 1e-5, except, in mode bisect, where two pieces' nearest
    # points lie equally far from the state to float32's resolution of the distance:
    # the nearest point of a union of pieces jumps from one to the other there, so a
    # float32 search may land on either (a few rollout states, corrected by 5 to 120
    # degrees, the points 2e-5 to 3e-4 apart). There JAX's answer must be as near as the
    # engine's to that resolution, and accepted to float32's rounding.
    ties = 0
    for i, (mode, _) in enumerate(CASES):
        qa, same = 1 + 4 * i, ~differ[:, i] | bisect[i]
        gap = np.abs(qj[:, qa : qa + 4] - qn[:, qa : qa + 4]).max(axis=1)
        tie = same & (gap > 1e-5) & (mode == "bisect")
        np.testing.assert_allclose(
            qj[same & ~tie, qa : qa + 4], qn[same & ~tie, qa : qa + 4], atol=1e-5
        )
        assert tie.sum() <= 0.03 * same.sum()
        ties += tie.sum()
        if tie.any():
            x, pj = quat.normalize(qpos[tie, qa : qa + 4]), quat.normalize(qj[tie, qa : qa + 4])
            an = quat.geodesic_angle(x, qn[tie, qa : qa + 4])
            np.testing.assert_allclose(quat.geodesic_angle(x, pj), an, rtol=1e-6, atol=2e-7)
            jl = limits.joints[i]
            mj = jl.to_map(pj)
            assert quat.geodesic_angle(mj, jl.limiter.correct(mj)).max() < 1e-5
    assert ties > 0  # (the rollout's states still reach such ties: the check above ran)
    np.testing.assert_array_equal(qj[:, 0], qpos[:, 0])
    assert not np.asarray(info["failed"]).any()


def _smaller(som, shift):
    """The default map's boundary with every facet moved ``shift`` (about radians of
    quaternion arc) toward its node: ``a -> a + shift c``, normalised."""
    t = np.array(som.boundary.table)
    for j in range(len(t)):
        c = t[j, :4]
        for f in range(int(t[j, T_NF])):
            a = t[j, T_PLANES + 4 * f : T_PLANES + 4 * f + 4] + shift * c
            t[j, T_PLANES + 4 * f : T_PLANES + 4 * f + 4] = a / np.linalg.norm(a)
    return Boundary(t, margin_deg=som.boundary.margin_deg, patch=som.boundary.patch)


def _fewer_facets(som, most):
    """The map's boundary with each piece cut to its ``most`` nearest facets (a table
    that stores fewer facets: the JAX params keep only those)."""
    t = np.array(som.boundary.table)
    t[:, T_NF] = np.minimum(t[:, T_NF], most)
    t[:, T_PLANES + 4 * most :] = 0.0
    return Boundary(t, margin_deg=som.boundary.margin_deg, patch=som.boundary.patch)


def test_per_world_boundaries_under_vmap(som, x64):
    """Each world its own boundary, one of them storing fewer facets (stack_params pads
    its table): every world equals the numba engine with its own limiter."""
    from jointlimit.mjx import limit, limit_params, stack_params

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    limits = [
        JointLimits(model, SOMLimiter(som, SPEC, mode="threshold", boundary=b), engine="numba")
        for b in (None, _smaller(som, 0.02), _fewer_facets(som, 12))
    ]
    jl = limits[0].joints[0]
    rng = np.random.default_rng(13)
    n = 24
    qpos = np.tile(model.qpos0, (3, n, 1))
    axes = np.cross(rng.normal(size=(3, n, 3)), [0.0, 0.0, 1.0])
    swing = quat.from_axis_angle(axes, np.deg2rad(rng.uniform(0.0, 90.0, (3, n))))
    qpos[..., :4] = jl.from_map(swing)
    qvel = rng.normal(size=(3, n, model.nv))
    params = [limit_params(lim) for lim in limits]
    widths = [p.joints[0].bnd.shape[1] for p in params]
    assert widths[2] == T_PLANES + 4 * 12 < widths[0] == widths[1]
    stacked = stack_params(params)
    qj, vj, info = jax.jit(jax.vmap(limit))(stacked, qpos, qvel)
    both = []
    for w, lim in enumerate(limits):
        qn, vn, moved = numba_answers(lim, qpos[w], qvel[w])
        np.testing.assert_allclose(np.asarray(qj)[w], qn, rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(vj)[w], vn, rtol=0, atol=1e-10)
        np.testing.assert_array_equal(np.asarray(info["moved"])[w], moved)
        both.append(lim.joints[0].limiter.is_valid(jl.to_map(qpos[0, :, :4])))
    # the two worlds' boundaries differ on some of the same states
    assert (both[0] != both[1]).any()


def test_limited_step_rollout_stays_finite(som):
    """Limited MJX steps of the arm with the boundary-judged map (float32): finite,
    no world flagged, and the corrected shoulders accepted by the boundary."""
    import contextlib
    import io

    from jointlimit.mjx import limit_params, limited_step

    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    lim = SOMLimiter(som, SPEC, mode="bisect", twist="free")
    limits = JointLimits(model, lim)
    worlds, steps = 8, 10
    # start from states the engine corrected, pushed on by the torques that got there
    _, qpos, qvel = _rollout_states(som, worlds=16, steps=120, seed=15)
    start = np.nonzero(limits.apply_batch(qpos.copy(), qvel.copy())[:, 0])[0][::7][:worlds]
    assert len(start) == worlds
    d0 = mjx.make_data(mjx.put_model(model))
    data = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (worlds,) + x.shape), d0)
    data = data.replace(
        qpos=jnp.asarray(qpos[start], jnp.float32), qvel=jnp.asarray(qvel[start], jnp.float32)
    )
    rng = np.random.default_rng(15)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    u = rng.uniform(lo, hi, size=(1, worlds, model.nu))
    ctrls = jnp.asarray(np.broadcast_to(u, (steps, worlds, model.nu)), jnp.float32)
    step = limited_step(model, limit_params(limits))

    def body(d, u):
        d, info = step(d, u)
        return d, (d.qpos, info["moved"][:, 0], info["failed"])

    _, (qs, moved, failed) = jax.jit(lambda d, u: jax.lax.scan(body, d, u))(data, ctrls)
    qs = np.asarray(qs, np.float64).reshape(steps * worlds, -1)
    assert np.isfinite(qs).all()
    assert not np.asarray(failed).any()
    moved = np.asarray(moved).reshape(-1)
    assert moved.any()
    # the corrected shoulders: inside the boundary to float32 rounding (the limiter's
    # own correction of them moves them by less than 1e-4 degrees)
    q = quat.normalize(qs[moved, :4])
    again = lim.correct(limits.joints[0].to_map(q))
    assert np.rad2deg(quat.geodesic_angle(again, limits.joints[0].to_map(q))).max() < 1e-4


def test_the_fallback_node_is_sought_among_every_piece(x64):
    """A map whose nodes near some inputs hold none of their own centres (nodes left
    between two clusters of data): the last fallback takes the nearest node of every
    piece that holds its centre, in JAX as in the numba engine, and no state is left
    outside (tests/test_boundary_query.py builds the map)."""
    from jointlimit.mjx import limit, limit_params

    try:  # tests/ on sys.path (pytest's default "prepend" import mode)
        from test_boundary_query import ONE_BALL_XML, two_cluster_map
    except ImportError:  # tests/ imported as a package
        from tests.test_boundary_query import ONE_BALL_XML, two_cluster_map

    som = two_cluster_map()
    lim = SOMLimiter(som, OutputSpec("geometric", n_nodes=2), mode="bisect")
    limits = JointLimits(mujoco.MjModel.from_xml_string(ONE_BALL_XML), lim, engine="numba")
    rng = np.random.default_rng(2)
    qpos = np.concatenate([quat.normalize(rng.normal(size=(200, 4))), som.boundary.table[:, :4]])
    qvel = rng.normal(size=(len(qpos), 3))
    qn, vn, moved = numba_answers(limits, qpos, qvel)
    assert lim.is_valid(qn).all() and moved.any()
    qj, vj, info = jax.jit(limit)(limit_params(limits), qpos, qvel)
    np.testing.assert_array_equal(np.asarray(info["moved"]), moved)
    np.testing.assert_allclose(np.asarray(qj), qn, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(vj), vn, rtol=0, atol=1e-10)
    assert not np.asarray(info["failed"]).any()


def _far_shoulder_chain():
    """One ball joint limited by ``shoulder_right.npz`` (bisect, its learned boundary),
    and 200 states whose joint is a uniformly random orientation outside it."""
    som = load_map(models_dir() / "shoulder_right.npz")
    model = mujoco.MjModel.from_xml_string(ball_chain_xml(1))
    lim = SOMLimiter(som, mode="bisect")
    limits = JointLimits(model, lim, engine="numba")
    rng = np.random.default_rng(7)
    x = quat.normalize(rng.normal(size=(600, 4)))
    x = x[~lim.is_valid(x)][:200]
    qpos = rng.normal(size=(len(x), model.nq))
    qpos[:, 1:5] = limits.joints[0].from_map(x)
    return limits, qpos, rng.normal(size=(len(x), model.nv))


def test_far_corrections_on_a_solid_map_equal_the_numba_engine_in_float32():
    """Far outside a solid map's pieces the projections take many rounds: where the
    engine gave up after 12 and JAX in float32 (holding within its slack) did not, the
    two answers lay up to 5 degrees apart. The shoulder map, 200 random orientations
    outside it, to 1e-5."""
    limits, qpos, qvel = _far_shoulder_chain()
    qpos, qvel, qn, vn, moved, qj, vj, info = float32_answers(limits, qpos, qvel)
    assert moved.all() and np.asarray(info["moved"]).all()
    np.testing.assert_allclose(qj[:, 1:5], qn[:, 1:5], rtol=0, atol=1e-5)


def test_far_corrections_on_a_solid_map_equal_the_numba_engine_in_float64(x64):
    from jointlimit.mjx import limit, limit_params

    limits, qpos, qvel = _far_shoulder_chain()
    qn, vn, moved = numba_answers(limits, qpos, qvel)
    qj, vj, _ = jax.jit(limit)(limit_params(limits), qpos, qvel)
    np.testing.assert_allclose(np.asarray(qj), qn, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(vj), vn, rtol=0, atol=1e-10)
