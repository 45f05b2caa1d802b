"""Chains of hinges composed and decomposed, against SciPy and brute force."""

import itertools

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.hinges import HingeChain

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from scipy_wxyz import rot_from_wxyz, rot_to_wxyz
except ImportError:  # tests/ imported as a package
    from tests.scipy_wxyz import rot_from_wxyz, rot_to_wxyz

EXACT_DEG = 1e-9
ORDERS = ["".join(p) for p in itertools.product("xyz", repeat=3) if p[0] != p[1] != p[2]]
OBLIQUE = {  # dm_control / gymnasium humanoid shoulders, and a skewed third hinge
    "humanoid_right": ([[2, 1, 1], [0, -1, 1]], [-85, -85], [60, 60]),
    "humanoid_left": ([[2, -1, 1], [0, 1, 1]], [-60, -60], [85, 85]),
    "skewed_three": ([[2, 1, 1], [0, -1, 1], [1, 0, 0.3]], [-85, -85, -60], [60, 60, 90]),
}


def _axes(order):
    return np.eye(3)[["xyz".index(c) for c in order]]


def _deg(a, b):
    return np.degrees(quat.geodesic_angle(a, b))


def _random_quats(rng, n):
    return quat.normalize(rng.normal(size=(n, 4)))


def _best_by_search(chain, q, rng, ranged):
    """Smallest geodesic angle (deg) from q to the chain, by multi-start L-BFGS-B."""
    bounds = list(zip(chain.lower, chain.upper, strict=True)) if ranged else None
    best = np.inf
    for _ in range(8):
        if ranged:
            x0 = rng.uniform(chain.lower, chain.upper)
        else:
            x0 = rng.uniform(-np.pi, np.pi, chain.size)
        res = minimize(lambda t: -abs(chain.compose(t) @ q), x0, bounds=bounds, method="L-BFGS-B")
        best = min(best, np.degrees(2 * np.arccos(min(1.0, -res.fun))))
    return best


@pytest.mark.parametrize("order", ORDERS)
def test_compose_matches_scipy_intrinsic_euler(order):
    rng = np.random.default_rng(0)
    t = rng.uniform(-np.pi, np.pi, (100, 3))
    q = HingeChain(_axes(order)).compose(t)
    ref = rot_to_wxyz(Rotation.from_euler(order.upper(), t))
    assert _deg(q, ref).max() < EXACT_DEG


@pytest.mark.parametrize("order", ["xy", "zx", "yz"])
def test_compose_two_hinges_matches_scipy(order):
    rng = np.random.default_rng(1)
    t = rng.uniform(-np.pi, np.pi, (50, 2))
    q = HingeChain(_axes(order)).compose(t)
    assert _deg(q, rot_to_wxyz(Rotation.from_euler(order.upper(), t))).max() < EXACT_DEG


def test_compose_oblique_axes_and_body_rotations_match_scipy():
    rng = np.random.default_rng(2)
    axes = np.array([[2.0, 1, 1], [0, -1, 1], [1, 0, 0.3]])
    between = quat.normalize(rng.normal(size=(2, 4)))
    chain = HingeChain(axes, between=between)
    t = rng.uniform(-np.pi, np.pi, (30, 3))
    unit = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    for row, q in zip(t, chain.compose(t), strict=True):
        r = Rotation.from_rotvec(row[0] * unit[0])
        r = r * rot_from_wxyz(between[0]) * Rotation.from_rotvec(row[1] * unit[1])
        r = r * rot_from_wxyz(between[1]) * Rotation.from_rotvec(row[2] * unit[2])
        assert _deg(q, rot_to_wxyz(r)) < EXACT_DEG


@pytest.mark.parametrize("order", ORDERS)
def test_decompose_every_euler_order_is_exact(order):
    rng = np.random.default_rng(3)
    chain = HingeChain(_axes(order))
    assert chain.spans
    q = _random_quats(rng, 200)
    t = chain.decompose(q)
    assert _deg(chain.compose(t), q).max() < EXACT_DEG
    # SciPy's own angles for the same orientation compose to it too (a check of SciPy's
    # convention against ours)
    ref = Rotation.from_euler(order.upper(), t).as_euler(order.upper())
    assert _deg(chain.compose(ref), q).max() < EXACT_DEG


def test_decompose_with_body_rotations_between_hinges_is_exact():
    rng = np.random.default_rng(4)
    # z, then y turned by Rz(90) (= -x), then x turned by Rz(90) Rx(90) (= y): orthogonal
    between = rot_to_wxyz(Rotation.from_euler("XYZ", [[0, 0, 90], [90, 0, 0]], degrees=True))
    chain = HingeChain(_axes("zyx"), between=between)
    assert chain.spans
    q = _random_quats(rng, 50)
    assert _deg(chain.compose(chain.decompose(q)), q).max() < EXACT_DEG


def test_parallel_axes_give_the_nearest_reachable_orientation():
    rng = np.random.default_rng(4)
    # Rx(90) turns the second hinge's y onto the first's z: the chain spans only 2-D
    between = rot_to_wxyz(Rotation.from_euler("XYZ", [[90, 0, 0], [0, 0, 0]], degrees=True))
    chain = HingeChain(_axes("zyx"), between=between)
    assert not chain.spans
    for q in _random_quats(rng, 3):
        got = _deg(chain.compose(chain.decompose(q)), q)
        assert got <= _best_by_search(chain, q, rng, ranged=False) + 1e-6


@pytest.mark.parametrize("order", ["zyx", "zyz", "xzx"])
def test_gimbal_lock_is_exact_and_keeps_the_split_nearest(order):
    chain = HingeChain(_axes(order))
    lock = np.pi / 2 if order[0] != order[2] else 0.0
    q = chain.compose([0.3, lock, 0.5])
    near = np.array([0.25, lock + 0.01, 0.4])
    t = chain.decompose(q, near=near)
    assert np.all(np.isfinite(t))
    assert _deg(chain.compose(t), q) < EXACT_DEG
    # the split of the locked pair is the one nearest `near` in the free direction
    assert abs(t[0] - near[0]) < 0.06


def test_decompose_returns_the_representative_nearest_near():
    chain = HingeChain(_axes("zyx"))
    t = np.array([0.4, -0.3, 0.2])
    near = t + np.array([2 * np.pi, 0.0, -2 * np.pi])
    out = chain.decompose(chain.compose(t), near=near)
    assert np.allclose(out, near, atol=1e-9)


@pytest.mark.parametrize("name", sorted(OBLIQUE))
def test_unreachable_orientation_gives_the_nearest_reachable_one(name):
    axes, _, _ = OBLIQUE[name]
    rng = np.random.default_rng(5)
    chain = HingeChain(axes)
    for q in _random_quats(rng, 4):
        got = _deg(chain.compose(chain.decompose(q)), q)
        assert got <= _best_by_search(chain, q, rng, ranged=False) + 1e-6


def test_two_hinges_nearest_beats_a_dense_grid():
    axes, lo, hi = OBLIQUE["humanoid_right"]
    chain = HingeChain(axes, lower=np.radians(lo), upper=np.radians(hi))
    grid = np.linspace(-np.pi, np.pi, 361)
    t = np.stack(np.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    inside = chain.in_range(t)
    composed = chain.compose(t)
    q = _random_quats(np.random.default_rng(6), 40)
    free = np.degrees(2 * np.arccos(np.clip(np.abs(q @ composed.T).max(1), 0, 1)))
    boxed = np.degrees(2 * np.arccos(np.clip(np.abs(q @ composed[inside].T).max(1), 0, 1)))
    assert np.all(_deg(chain.compose(chain.decompose(q)), q) <= free + 1e-9)
    a = chain.nearest(q)
    assert chain.in_range(a).all()
    assert np.all(_deg(chain.compose(a), q) <= boxed + 1e-9)


@pytest.mark.parametrize("name", ["cmu_humerus", "skewed_three", "humanoid_right"])
def test_nearest_within_ranges_matches_a_bounded_search(name):
    if name == "cmu_humerus":
        axes, lo, hi = _axes("zyx"), [-90, -90, -60], [90, 90, 90]
    else:
        axes, lo, hi = OBLIQUE[name]
    chain = HingeChain(axes, lower=np.radians(lo), upper=np.radians(hi))
    rng = np.random.default_rng(7)
    for q in _random_quats(rng, 4):
        a = chain.nearest(q)
        assert chain.in_range(a)
        assert _deg(chain.compose(a), q) <= _best_by_search(chain, q, rng, ranged=True) + 1e-6


def test_nearest_keeps_reachable_in_range_orientations_exactly():
    chain = HingeChain(_axes("zyx"), lower=np.radians([-90, -90, -60]), upper=np.radians([90] * 3))
    rng = np.random.default_rng(8)
    t = rng.uniform(chain.lower, chain.upper, (100, 3))
    q = chain.compose(t)
    a = chain.nearest(q, near=t)
    assert chain.in_range(a).all()
    assert _deg(chain.compose(a), q).max() < EXACT_DEG


def test_nearest_in_range_is_better_than_clamping_the_angles():
    chain = HingeChain(_axes("zyx"), lower=np.radians([-30, -30, -30]), upper=np.radians([30] * 3))
    rng = np.random.default_rng(9)
    q = _random_quats(rng, 100)
    clamped = chain.clamp(chain.decompose(q))
    nearest = chain.nearest(q)
    d_clamp, d_near = _deg(chain.compose(clamped), q), _deg(chain.compose(nearest), q)
    assert np.all(d_near <= d_clamp + 1e-9)
    assert np.any(d_near < d_clamp - 1.0)  # clamping is visibly worse somewhere


def test_clamp_and_in_range():
    chain = HingeChain(_axes("xy"), lower=[-1.0, -0.5], upper=[1.0, 0.5])
    assert np.allclose(chain.clamp([[2.0, -1.0]]), [[1.0, -0.5]])
    assert chain.in_range([0.0, 0.0]) and not chain.in_range([0.0, 0.6])


def test_rate_jacobian_matches_finite_differences():
    rng = np.random.default_rng(10)
    chain = HingeChain([[2, 1, 1], [0, -1, 1], [1, 0, 0.3]], between=_random_quats(rng, 2))
    t = rng.uniform(-2, 2, 3)
    jac = chain.rate_jacobian(t)
    h = 1e-6
    q = chain.compose(t)
    for k in range(3):
        dt = np.zeros(3)
        dt[k] = h
        dq = (chain.compose(t + dt) - chain.compose(t - dt)) / (2 * h)
        omega = 2 * quat.multiply(quat.conjugate(q), dq)[1:]  # body-frame rate
        assert np.allclose(jac[:, k], omega, atol=1e-7)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"axes": [[1, 0, 0]]}, "shape"),
        ({"axes": [[1, 0, 0]] * 4}, "shape"),
        ({"axes": [[1, 0, 0], [0, 0, 0]]}, "non-zero"),
        ({"axes": [[1, 0, 0], [0, np.nan, 1]]}, "finite"),
        ({"axes": [[1, 0, 0], [0, 1, 0]], "between": [[1, 0, 0, 0]] * 2}, "between"),
        ({"axes": [[1, 0, 0], [0, 1, 0]], "lower": [1, 0], "upper": [0, 1]}, "lower <= upper"),
    ],
)
def test_bad_chains_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HingeChain(**kwargs)


def test_bad_angles_are_refused():
    chain = HingeChain(_axes("xy"))
    with pytest.raises(ValueError, match="trailing axis of 2 \\(one per hinge\\)"):
        chain.compose([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        chain.compose([np.inf, 0.0])
    with pytest.raises(quat.GeometryError, match="must be an array of numbers"):
        chain.compose([[0.0, 0.0], [0.0]])
    with pytest.raises(ValueError):
        chain.decompose([0.0, 0.0, 0.0, 0.0])
