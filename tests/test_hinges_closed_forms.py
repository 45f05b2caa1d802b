"""The closed forms behind composite-joint corrections: aiming the limb with two or three
hinges (Paden and Kahan's second subproblem), the pair matrices of the nearest-angle
solve, the rates' small least-squares solve, and the twist-free correction they make,
each against an independent or slower reference."""

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointlimit import JointLimits, SwingCone
from jointlimit.geometry import hinges
from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.hinges import HingeChain
from jointlimit.runtime import composite

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from scipy_wxyz import rot_from_wxyz
except ImportError:  # tests/ imported as a package
    from tests.scipy_wxyz import rot_from_wxyz


def _random_chain(rng, n, limited=False):
    axes = rng.normal(size=(n, 3))
    between = quat.normalize(rng.normal(size=(n - 1, 4)))
    if not limited:
        return HingeChain(axes, between=between)
    lo = rng.uniform(-2.5, -0.5, n)
    return HingeChain(axes, between=between, lower=lo, upper=lo + rng.uniform(1.0, 3.5, n))


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle(a, b):
    a, b = _unit(a), _unit(b)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("limited", [False, True])
def test_point_turns_the_limb_onto_the_direction_exactly(n, limited):
    rng = np.random.default_rng(10 + n + 2 * limited)
    for _ in range(6):
        chain = _random_chain(rng, n, limited)
        limb = _unit(rng.normal(size=3))
        lo = np.where(np.isfinite(chain.lower), chain.lower, -3.0)
        hi = np.where(np.isfinite(chain.upper), chain.upper, 3.0)
        t = rng.uniform(lo, hi, size=(100, n))
        u = Rotation.from_matrix(rot_from_wxyz(chain.compose(t)).as_matrix()).apply(limb)
        near = np.clip(t + rng.normal(scale=0.2, size=t.shape), lo, hi)
        got = chain.point(u, limb, near=near)
        found = ~np.isnan(got[:, 0])
        assert found.mean() > 0.9  # every direction has a solution; ranges cut a few
        reached = rot_from_wxyz(chain.compose(got[found])).apply(limb)  # SciPy turns it
        assert np.degrees(_angle(reached, u[found])).max() < 1e-9
        assert chain.in_range(got[found]).all()


def test_two_hinges_take_the_solution_nearest_near():
    rng = np.random.default_rng(2)
    for _ in range(10):
        chain = _random_chain(rng, 2)
        limb = _unit(rng.normal(size=3))
        t = rng.uniform(-3.0, 3.0, size=(50, 2))
        near = t + rng.normal(scale=0.5, size=t.shape)
        got = chain.point(quat.rotate(chain.compose(t), limb), limb, near=near)
        # t solves it too: the answer (wrapped) is at least as near
        wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
        d_got = np.sum(wrap(got - near) ** 2, axis=1)
        d_t = np.sum(wrap(t - near) ** 2, axis=1)
        assert np.all(d_got <= d_t + 1e-9)


def test_three_hinges_keep_the_hinge_nearest_the_limb():
    # the CMU humerus: z, y, x on one body, the limb along -y: ry is its twist
    chain = HingeChain(np.eye(3)[[2, 1, 0]], lower=np.radians([-90, -90, -60]),
                       upper=np.radians([90, 90, 90]))  # fmt: skip
    limb = np.array([0.0, -1.0, 0.0])
    rng = np.random.default_rng(3)
    t = rng.uniform(-0.6, 0.6, size=(40, 3))
    near = t + rng.normal(scale=0.05, size=t.shape)
    got = chain.point(quat.rotate(chain.compose(t), limb), limb, near=near)
    assert np.array_equal(got[:, 1], near[:, 1])  # kept, the other two solved
    reached = quat.rotate(chain.compose(got), limb)
    assert np.degrees(_angle(reached, quat.rotate(chain.compose(t), limb))).max() < 1e-9


def test_point_finds_nothing_out_of_reach_or_out_of_range():
    # z then x, limb along x: the limb stays in the xy plane, whatever the angles
    chain = HingeChain([[0, 0, 1], [1, 0, 0]])
    got = chain.point([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]], [1.0, 0.0, 0.0])
    assert np.isnan(got[0]).all() and np.allclose(got[1], [np.pi / 2, got[1, 1]])
    narrow = HingeChain([[0, 0, 1], [0, 1, 0]], lower=[-0.1, -0.1], upper=[0.1, 0.1])
    assert np.isnan(narrow.point([-1.0, 0.0, 0.0], [1.0, 0.0, 0.0])).all()


def test_point_refusals():
    chain = HingeChain([[0, 0, 1], [1, 0, 0]])
    for direction, limb, match in (
        ([0.0, 0.0], [1, 0, 0], "direction"),
        ([0.0, np.nan, 1.0], [1, 0, 0], "direction"),
        ([0.0, 0.0, 0.0], [1, 0, 0], "direction"),
        ([0.0, 0.0, 1.0], [0, 0, 0], "limb"),
        ([0.0, 0.0, 1.0], [1, 0], "limb"),
    ):
        with pytest.raises(ValueError, match=match):
            chain.point(direction, limb)
    with pytest.raises(ValueError, match="near"):
        chain.point([0.0, 0.0, 1.0], [1, 0, 0], near=[0.0])


def _pair_matrix_by_products(nax, n, cs, g, a, b):
    """The definition: <prod, g> at the four unit vectors of slots a and b."""
    out = []
    for ua, ub in (((1, 0), (1, 0)), ((1, 0), (0, 1)), ((0, 1), (1, 0)), ((0, 1), (0, 1))):
        c = cs.copy()
        c[a], c[b] = ua, ub
        out.append(hinges._inner(nax, n, c, g))
    return tuple(out)


@pytest.mark.parametrize("n", [2, 3])
def test_pair_matrices_equal_the_products(n):
    rng = np.random.default_rng(4)
    for _ in range(30):
        chain = _random_chain(rng, n)
        t = rng.uniform(-3, 3, n)
        cs = np.stack([np.cos(t / 2), np.sin(t / 2)], axis=1)
        g = tuple(quat.normalize(rng.normal(size=4)))
        for a, b in ((0, 1),) if n == 2 else ((0, 1), (0, 2), (1, 2)):
            got = hinges._pair_matrix(chain._nax, n, cs, g, a, b)
            ref = _pair_matrix_by_products(chain._nax, n, cs, g, a, b)
            np.testing.assert_allclose(got, ref, atol=1e-14)


def test_nearest_equals_the_slow_pair_matrices(monkeypatch):
    """HingeChain.nearest with the closed-form pair matrices against the same solve built
    on the products (the implementation before them): as near, to rounding."""
    rng = np.random.default_rng(5)
    cases = []
    for n in (2, 3):
        for k in range(8):
            chain = _random_chain(rng, n, limited=k % 2 == 1)
            q = quat.normalize(rng.normal(size=(60, 4)))
            near = rng.uniform(-1, 1, (60, n))
            cases.append((chain, q, near, chain.nearest(q, near=near)))
    monkeypatch.setattr(hinges, "_pair_matrix", _pair_matrix_by_products)
    for chain, q, near, fast in cases:
        slow = chain.nearest(q, near=near)
        v_fast = np.abs(np.sum(chain.compose(fast) * q, axis=-1))
        v_slow = np.abs(np.sum(chain.compose(slow) * q, axis=-1))
        assert np.all(v_fast >= v_slow - 1e-12)


# two shoulders on one torso: oblique two hinges (gymnasium) and z-y-x (the CMU humerus)
XML = """
<mujoco>
  <default><joint limited="true"/><geom type="capsule" size="0.03" mass="1"/></default>
  <worldbody>
    <body name="torso"><geom type="box" size="0.1 0.1 0.2"/>
      <body name="r_upper" pos="0 -0.2 0.15">
        <joint name="r_sh1" type="hinge" axis="2 1 1" range="-85 60"/>
        <joint name="r_sh2" type="hinge" axis="0 -1 1" range="-85 60"/>
        <geom fromto="0 0 0 .16 -.16 -.16"/>
        <body name="r_lower" pos=".18 -.18 -.18"><geom type="sphere" size="0.02"/></body>
      </body>
      <body name="l_upper" pos="0 0.2 0.15" quat="0.9 0.1 0.3 0.2">
        <joint name="l_rz" type="hinge" axis="0 0 1" range="-90 90"/>
        <joint name="l_ry" type="hinge" axis="0 1 0" range="-90 90"/>
        <joint name="l_rx" type="hinge" axis="1 0 0" range="-60 90"/>
        <geom fromto="0 0 0 0 -0.3 0"/>
        <body name="l_lower" pos="0 -0.3 0"><geom type="sphere" size="0.02"/></body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _rounds_reference(cj, t0):
    """The projection rounds alone (steps 1-2 of composite's docstring, without step 0),
    written with the public HingeChain: the angles, or None where the rounds end outside."""
    c, lim = cj.chain, cj.limit
    limb = lim.limb_axis
    out = lim.correct_one(tuple(c.compose(t0)))
    new = t0.copy()
    for _ in range(composite.ROUNDS):
        target = np.array(out)
        for _ in range(composite.TWIST_STEPS):
            new = c.nearest(target, near=new)
            if abs(np.dot(c.compose(new), target)) >= hinges._EXACT:
                break
            rel = quat.multiply(quat.conjugate(np.array(out)), c.compose(new))
            target = quat.multiply(np.array(out), quat.swing_twist(rel, limb)[1])
        again = lim.correct_one(tuple(c.compose(new)))
        if again is None:
            return new
        out = again
    return None


@pytest.mark.parametrize("group", ["r_sh1+r_sh2", "l_rz+l_ry+l_rx"])
def test_twist_free_correction_takes_the_cones_direction(group):
    """Step 0: the corrected limb direction is the cone's own projection of it (the
    nearest direction in the cone), so no farther than the rounds' answer; in range."""
    model = mujoco.MjModel.from_xml_string(XML)
    cone = SwingCone(30.0, twist="free")
    limits = JointLimits(model, cone, joints=[group], engine="python")
    (cj,) = limits.composites
    c, lim = cj.chain, cj.limit
    rng = np.random.default_rng(7)
    checked = exact = 0
    for _ in range(150):
        t0 = rng.uniform(c.lower, c.upper)
        q0 = c.compose(t0)
        if lim.correct_one(tuple(q0)) is None:
            continue
        qpos = np.array(model.qpos0)
        qpos[cj.qadr] = t0 + cj.ref
        angles, _ = cj.correct_one(qpos, np.zeros(model.nv), False, 0.0)
        new = angles - cj.ref
        assert c.in_range(new, tol=1e-12)
        d0 = quat.rotate(q0, lim.limb_axis)
        d_new = quat.rotate(c.compose(new), lim.limb_axis)
        assert lim.correct_one(tuple(c.compose(new))) is None  # accepted
        cone_dir = quat.rotate(lim.correct(q0), lim.limb_axis)  # the cone, as a ball joint
        if _angle(d_new, cone_dir) < 1e-9:
            exact += 1
        ref = _rounds_reference(cj, t0)
        if ref is not None:
            d_ref = quat.rotate(c.compose(ref), lim.limb_axis)
            # (the rounds stop anywhere the cone accepts: up to its tolerance outside)
            assert _angle(d0, d_new) <= _angle(d0, d_ref) + np.radians(cone.tol_deg) + 1e-12
            checked += 1
    assert checked > 30 and exact > 0.8 * checked
