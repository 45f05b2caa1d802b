"""Composite joints: two or three hinges along one chain governed as one orientation.

Almost no humanoid that MuJoCo users run has a ball-joint shoulder: dm_control's and
gymnasium's humanoids use two hinges on oblique axes, the CMU humanoid three (z, y, x),
robot arms pitch/roll/yaw hinges on separate bodies. :class:`JointLimits` governs such a
group when ``joints=`` names it as a tuple (``("r_humerus_rz", "r_humerus_ry",
"r_humerus_rx")``), as ``"a+b+c"``, or as ``"shoulders"`` (:func:`find_shoulders`).

What the limiter judges is the chain's orientation (:class:`~jointlimit.geometry.hinges.
HingeChain`: the last hinge's body relative to the first hinge's body at rest; offsets
between bodies do not matter), in the same frames as a ball joint (limb axis in the last
hinge's body, neutral orientation in the first's). A correction:

1. the limiter's corrected orientation is mapped back to hinge angles: the nearest
   orientation the hinges reach *within their own ranges*
   (:meth:`HingeChain.nearest`; exact where three hinges span the rotation group);
   For a limiter that leaves twist free only the limb's direction matters, so the
   target's twist about the limb is free too: angles and twist alternate
   (:data:`TWIST_STEPS`, each step lowering the same distance) toward the in-range
   orientation nearest *any* twist of the corrected one;
2. two hinges reach only a surface of orientations, and the ranges cut it, so the
   orientation reached may still lie a little outside the limiter's set: step 1 repeats
   (alternating projections) up to :data:`ROUNDS` times, until the limiter accepts it;
3. where the rounds end outside (the limiter's set and the in-range orientations meet
   at a shallow angle, or near a singular direction of two hinges), a last resort
   bisects the straight segment in angle space from there to the neutral orientation's
   angles, keeping the accepted end (:data:`BISECT_STEPS`): accepted and in range, not
   necessarily the nearest such state;
4. velocities as for a ball joint: the hinge rates give the last body's angular velocity
   ``omega = J rates``; its outward swing rate (and twist rate, for a twist-holding
   limiter) is removed (:meth:`JointLimit.clip_velocity_one`) and the rates come back by
   (damped) least squares, which never adds speed (``|J rates'| <= |omega'| <=
   |omega|``; ``omega`` is the angular velocity before the correction, kept across it
   as a ball joint's is).

Defaults: the limb axis points from the last hinge to its body's first child body (or
first geom), as for a ball joint; the neutral orientation is the chain's orientation at
the middle of each limited hinge's range (the reference for an unlimited one), so a cone
sits in the middle of the box the model's author allowed. Both are overridable per
group (keys: the tuple or ``"a+b"``) and read from custom numerics
``jointlimit:a+b:limb_axis`` / ``:neutral`` like a ball joint's.

Step 0, first, for a limiter that leaves twist free (the cone of ``jointlimit
simulate``, a twist-free map): only the limb's direction is judged, and two hinges
reach every direction near a generic pose, so the hinges are turned to put the limb on
the corrected direction exactly, in closed form (Paden and Kahan's second subproblem;
three hinges keep the angle of the hinge whose axis lies closest to the limb, the
CMU humerus's twist, and solve the other two: :meth:`HingeChain.point`). Where that
lands in range and the limiter accepts it, steps 1-3 are skipped; where not (out of
reach, or out of range), they run as above. The direction reached is the limiter's
own, so it is never farther from the state than what the projection rounds reach.

Engines: the Python path (:meth:`CompositeJoint.correct_one`) and the numba engine
(:mod:`jointlimit.runtime.hinge_kernels`, where ``JointLimits`` runs numba and the
limiter has a kernel) share one plain-float copy of steps 0-4 (:func:`correct_angles`,
:func:`clip_rates`) and agree bit for bit. The numba engine's :meth:`JointLimits.apply`
is one compiled call by address for groups and ball joints
(:func:`~jointlimit.runtime.hinge_kernels.apply_all_ptrs`); ``attached()`` (the Python
dispatcher) and ``attached(compiled=True)`` (the C callback, the same kernels) run them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import mujoco
import numpy as np

from ..errors import Error
from ..geometry import frames, hinges
from ..geometry import quaternion as quat
from ..geometry.hinges import HingeChain
from .attach import JointLimit, JointLimitError, joint_id

__all__ = [
    "CompositeJoint",
    "CompositeJointError",
    "ROUNDS",
    "bind",
    "find_shoulders",
    "group_name",
    "hinge_joints",
    "split_names",
    "split_pairs",
]

#: Most projection rounds of one correction (step 2 of the module docstring).
ROUNDS = 4
#: For a limiter that leaves twist free: steps alternating the hinge angles and the
#: twist about the limb they reach best, per round.
TWIST_STEPS = 3
#: Halvings of the last resort (step 3 of the module docstring): 2^-20 of the segment.
BISECT_STEPS = 20
_HINGE = mujoco.mjtJoint.mjJNT_HINGE
_SLIDE = mujoco.mjtJoint.mjJNT_SLIDE
_SHOULDER_WORDS = ("shoulder", "humerus")
# The rates' least squares: plain (a 1e-12 guard) unless the rates come out above
# _RATE_BOUND |omega| (near gimbal lock), then damped by 1e-3: J's columns are unit
# vectors, so J^T J is O(1), and the damped rates stay below |omega| / (2 sqrt(1e-3)),
# 16 |omega|. (Undamped, the CMU humerus spun up to 1e4 rad/s there and diverged.)
_EXACT_DAMPING = 1e-12
_DAMPING = 1e-3
_RATE_BOUND = 16.0


class CompositeJointError(Error, ValueError):
    """A group of joints cannot be governed as one orientation."""


def _joint_name(model, j: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"


def hinge_joints(model: mujoco.MjModel) -> list[str]:
    """Names of the model's hinge joints, in joint order."""
    return [_joint_name(model, j) for j in range(model.njnt) if model.jnt_type[j] == _HINGE]


def group_name(hinges_: Sequence[str]) -> str:
    """``"a+b+c"``: the name a composite joint goes by."""
    return "+".join(hinges_)


def is_group(name) -> bool:
    """True for a tuple/list of names or a ``"a+b"`` string."""
    return isinstance(name, (tuple, list)) or (isinstance(name, str) and "+" in name)


def split_names(model: mujoco.MjModel, names) -> list:
    """``names`` with ``"shoulders"`` expanded (:func:`find_shoulders`) and every group
    (``"a+b"`` or a sequence) as a tuple of stripped hinge names."""
    out = []
    for name in names:
        if isinstance(name, str) and name.strip() == "shoulders":
            out.extend(find_shoulders(model))
        elif isinstance(name, str) and "+" in name:
            out.append(tuple(s.strip() for s in name.split("+")))
        elif isinstance(name, (tuple, list)):
            out.append(tuple(name))
        else:
            out.append(name)
    return out


def _ancestors(model, body: int) -> list[int]:
    """``body`` and its ancestors up to (not including) the world, nearest first."""
    chain = []
    while body > 0:
        chain.append(body)
        body = int(model.body_parentid[body])
    return chain


def _rotational(model, j: int) -> bool:
    return model.jnt_type[j] != _SLIDE


def _link(model, a: int, b: int) -> np.ndarray:
    """The fixed rotation from joint ``a``'s body frame to joint ``b``'s (``b`` after ``a``
    on one chain, no rotational joint between them), or a CompositeJointError."""
    name_a, name_b = _joint_name(model, a), _joint_name(model, b)
    ba, bb = int(model.jnt_bodyid[a]), int(model.jnt_bodyid[b])
    up = _ancestors(model, bb)
    if ba not in up:
        raise CompositeJointError(
            f"hinges {name_a!r} and {name_b!r} are not on one chain: body "
            f"{_body_name(model, bb)!r} does not descend from {_body_name(model, ba)!r}"
        )
    path = up[: up.index(ba)][::-1]  # bodies below ba down to bb, top first
    # every joint moving the chain between a and b: later joints of ba, joints of the
    # bodies between, earlier joints of bb
    between = [j for j in range(a + 1, model.njnt) if model.jnt_bodyid[j] == ba and j < b]
    for body in path:
        start = int(model.body_jntadr[body])
        for j in range(start, start + int(model.body_jntnum[body])):
            if j < b or body != bb:
                between.append(j)
    for j in between:
        if _rotational(model, j):
            raise CompositeJointError(
                f"joint {_joint_name(model, j)!r} turns the chain between hinges "
                f"{name_a!r} and {name_b!r}: name the hinges of one group consecutively"
            )
    c = quat.identity()
    for body in path:
        c = quat.multiply(c, model.body_quat[body])
    return c


def _body_name(model, b: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"#{b}"


def _hinge_ids(model, names: Sequence[str]) -> list[int]:
    """Joint ids of a group, checked, in kinematic order."""
    label = group_name(names)
    if not 2 <= len(names) <= hinges.MAX_HINGES:
        raise CompositeJointError(
            f"composite joint {label!r}: a group takes 2 or 3 hinges; got {len(names)}"
        )
    if len(set(names)) != len(names):
        raise CompositeJointError(f"composite joint {label!r} names a hinge twice")
    ids = []
    kinds = {v: k.removeprefix("mjJNT_").lower() for k, v in mujoco.mjtJoint.__members__.items()}
    for name in names:
        if not isinstance(name, str):
            raise CompositeJointError(
                f"composite joint {label!r}: hinge names must be strings; got {name!r}"
            )
        j = joint_id(model, name)
        if j < 0:
            raise CompositeJointError(
                f"composite joint {label!r}: unknown joint {name!r}; the model's hinges: "
                f"{', '.join(hinge_joints(model)) or 'none'}"
            )
        if model.jnt_type[j] != _HINGE:
            raise CompositeJointError(
                f"composite joint {label!r}: joint {name!r} is a "
                f"{kinds.get(int(model.jnt_type[j]), '?')} joint, not a hinge"
            )
        ids.append(int(j))
    return sorted(ids)  # tree order: a descendant's joints come after its ancestors'


@dataclasses.dataclass(eq=False)
class CompositeJoint:
    """A governed group of hinges (see the module docstring).

    Attributes:
        hinges: the hinge names in kinematic order.
        chain: their :class:`HingeChain` (angles from the reference ``qpos0``).
        limit: a :class:`JointLimit` named ``"a+b"`` holding the limiter, limb axis and
            neutral orientation: the same frame maths as a ball joint's.
        qadr, vadr: each hinge's ``qpos`` / ``qvel`` address.
        ref: each hinge's reference angle (``qpos0``).
        centre: in-range angles the limiter accepts (those of the neutral orientation),
            the far end of the last resort's bisection; None where there are none.
    """

    hinges: tuple[str, ...]
    chain: HingeChain
    limit: JointLimit
    qadr: np.ndarray
    vadr: np.ndarray
    ref: np.ndarray
    centre: np.ndarray | None = None

    @property
    def name(self) -> str:
        return group_name(self.hinges)

    @property
    def limiter(self):
        return self.limit.limiter

    def angles(self, qpos) -> np.ndarray:
        """``(..., n)`` hinge angles from the reference, from ``qpos (..., nq)``."""
        return np.asarray(qpos)[..., self.qadr] - self.ref

    def orientation(self, qpos) -> np.ndarray:
        """``(..., 4)`` the chain's orientation from ``qpos (..., nq)``."""
        return self.chain.compose(self.angles(qpos))

    def angular_velocity(self, qpos, qvel) -> np.ndarray:
        """``(..., 3)`` the last body's angular velocity in its own frame."""
        jac = self.chain.rate_jacobian(self.angles(qpos))
        return np.einsum("...ij,...j->...i", jac, np.asarray(qvel)[..., self.vadr])

    def torques(self, qpos, tau) -> np.ndarray:
        """``(..., n)`` hinge torques doing the work of a body torque ``tau (..., 3)``
        (last body's frame): ``J^T tau``."""
        jac = self.chain.rate_jacobian(self.angles(qpos))
        return np.einsum("...ij,...i->...j", jac, tau)

    def violation(self, qpos) -> np.ndarray:
        """Degrees ``(...)`` by which the chain's orientation is outside the limiter."""
        return self.limiter.violation(self.limit.to_map(self.orientation(qpos)))

    def correct_one(self, qpos, qvel, clip_velocity: bool, t: float):
        """The corrected ``(angles + ref, rates)`` of one simulation, or None if the
        limiter accepts the current orientation. Nothing is written."""
        ang = [float(qpos[a]) for a in self.qadr]
        if not all(math.isfinite(v) for v in ang):
            raise JointLimitError(
                f"joint {self.name!r} has non-finite hinge angles {ang} at t={t:g}; "
                "the simulation diverged before the correction"
            )
        c, lim = self.chain, self.limit
        t0 = np.array(ang) - self.ref
        new = np.empty(c.size)
        has_centre = self.centre is not None
        centre = self.centre if has_centre else t0
        limb = tuple(lim.limb_axis.tolist())
        work, cs = np.empty(WORK), np.empty(CS_SHAPE)
        status, q = correct_angles(
            c._nax, c.size, c._d, c.lower, c.upper, t0, centre, has_centre, limb,
            free_code(lim), _python_limit, lim, new, work, cs,
        )  # fmt: skip
        if status == 0:
            return None
        if status < 0:
            raise JointLimitError(
                f"joint {self.name!r}: limiter {self.limiter!r} returned a "
                f"non-finite orientation at t={t:g}"
            )
        rates = None
        if clip_velocity:
            r = np.array([float(qvel[v]) for v in self.vadr])
            if not np.all(np.isfinite(r)):
                raise JointLimitError(
                    f"joint {self.name!r} has non-finite hinge rates {r.tolist()} at t={t:g}"
                )
            rates = np.empty(c.size)
            ndir = tuple(lim.neutral_direction.tolist())
            jac = np.empty((3, 3))
            clip_rates(
                c._nax, c.size, c._d, t0, new, q, r, limb, ndir, lim.holds_twist, rates, cs, jac
            )
        return new + self.ref, rates


# ----------------------------------------- one group's correction, in plain floats
# Shared by the Python path (limit = _python_limit, ctx = the JointLimit) and the
# compiled one (jointlimit.runtime.hinge_kernels: a compiled limit and its parameters).
def _python_limit(q, ctx):
    """``(moved, orientation)``: the JointLimit ``ctx``'s correction of ``q``."""
    out = ctx.correct_one(q)
    if out is None:
        return False, q
    return True, out


# Squared distance (1e-10 rad) below which two unit directions count as one for a cone
# whose tolerance is at least _TRUSTED_TOL_DEG (1.7e-9 rad).
_SAME_DIRECTION = 1e-20
_TRUSTED_TOL_DEG = 1e-7


def free_code(limit: JointLimit) -> int:
    """``free`` of :func:`correct_angles` for a group's :class:`JointLimit`: 0 its
    limiter holds twist, 1 it leaves twist free, 2 it is a twist-free
    :class:`~jointlimit.geometry.cone.SwingCone` (exactly that class) with a tolerance
    of at least 1e-7 deg, which accepts any orientation whose limb direction is its
    corrected one's to 1e-10 rad."""
    from ..geometry.cone import SwingCone

    if limit.holds_twist:
        return 0
    lim = limit.limiter
    return 2 if type(lim) is SwingCone and lim.tol_deg >= _TRUSTED_TOL_DEG else 1


def _finite4(q) -> bool:
    return (
        math.isfinite(q[0]) and math.isfinite(q[1]) and math.isfinite(q[2]) and math.isfinite(q[3])
    )


#: Scratch space :func:`correct_angles` and :func:`clip_rates` take (passed in, never
#: allocated or reshaped there: in compiled code either costs more than a two-hinge
#: solve): ``work``, :data:`WORK` floats (a row of angles, :func:`hinges._nearest`'s
#: trial), and ``cs``, a :data:`CS_SHAPE` array: ``cs[0]`` the half-angle cosines and
#: sines of the angles before the correction, ``cs[1]`` after it, ``cs[2]``
#: :func:`hinges._nearest`'s.
WORK = 2 * hinges.MAX_HINGES
CS_SHAPE = (3, hinges.MAX_HINGES, 2)


def correct_angles(
    nax, n, d, lo, hi, t0, centre, has_centre, limb, free, limit, ctx, new, work, cs
):
    """Steps 0-3 of the module docstring for angles ``t0``: ``(status, orientation)``,
    the corrected angles in ``new`` (scratch ``work``, ``cs``: :data:`WORK`). Status
    0: the limiter accepts ``t0`` (``new`` untouched); 1: corrected; -1: the limiter
    returned a non-finite orientation. ``free`` (:func:`free_code`): 0 the limiter
    holds twist, 1 it leaves twist free, 2 it also accepts whatever has its corrected
    limb direction (the cone: step 0's answer needs no second look)."""
    cs0 = cs[0]  # kept for clip_rates
    hinges._halves(t0, n, cs0)
    q = hinges._compose_cs(nax, n, d, cs0)
    moved, out = limit(q, ctx)
    if not moved:
        return 0, q
    row = work[0:n]
    trial = work[hinges.MAX_HINGES : 2 * hinges.MAX_HINGES]
    csn = cs[1]  # new's, for clip_rates
    if free and _finite4(out):
        # step 0: only the limb's direction matters; where the hinges turn it onto the
        # corrected direction within their ranges (closed form), that is the answer
        u = quat.rotate_floats(out, limb)
        if hinges._point(nax, n, d, limb, u, lo, hi, t0, cs0, new):
            hinges._halves(new, n, csn)
            q = hinges._compose_cs(nax, n, d, csn)
            if free == 2:
                v = quat.rotate_floats(q, limb)
                e = (v[0] - u[0], v[1] - u[1], v[2] - u[2])
                if hinges._dot3(e, e) < _SAME_DIRECTION:
                    return 1, q
            moved, _ = limit(q, ctx)
            if not moved:
                return 1, q
    for k in range(n):
        new[k] = t0[k]
    for _ in range(ROUNDS):
        if not _finite4(out):
            return -1, q
        target = out
        for _ in range(TWIST_STEPS if free else 1):
            for k in range(n):
                row[k] = new[k]
            if hinges._nearest(nax, n, d, target, lo, hi, row, new, cs[2], trial) >= hinges._EXACT:
                break  # reached exactly: its twist is the target's
            if free:  # the twist about the limb that the hinges reach best
                q = hinges._compose(nax, n, d, new)
                oc = (out[0], -out[1], -out[2], -out[3])
                twist = quat.swing_twist_floats(quat.mul_floats(oc, q), limb)[1]
                target = quat.mul_floats(out, twist)
        hinges._halves(new, n, csn)
        q = hinges._compose_cs(nax, n, d, csn)
        moved, out = limit(q, ctx)
        if not moved:
            return 1, q
    if has_centre:
        # the accepted end of a bisection from the angles reached (in range, not
        # accepted) to the centre's (in range, accepted; the box is convex)
        bad, good = 0.0, 1.0
        q = hinges._compose(nax, n, d, centre)
        for _ in range(BISECT_STEPS):
            mid = 0.5 * (bad + good)
            for k in range(n):
                row[k] = new[k] + mid * (centre[k] - new[k])
            qm = hinges._compose(nax, n, d, row)
            moved, out = limit(qm, ctx)
            if moved:
                bad = mid
            else:
                good, q = mid, qm
        for k in range(n):
            new[k] = new[k] + good * (centre[k] - new[k])
        hinges._halves(new, n, csn)
    return 1, q


def clip_rates(nax, n, d, t0, new, q, rates, limb, ndir, holds, out, cs, jac):
    """Step 4 of the module docstring: the hinge rates (into ``out``) after a
    correction from angles ``t0`` to ``new`` (orientation ``q``; ``cs``: what
    :func:`correct_angles` left there, the half angles of ``t0`` and of ``new``;
    ``jac``: a ``(3, 3)`` scratch array)."""
    hinges._rates(nax, n, d, cs[0], jac)
    w0, w1, w2 = 0.0, 0.0, 0.0
    for k in range(n):
        w0 += jac[0, k] * rates[k]
        w1 += jac[1, k] * rates[k]
        w2 += jac[2, k] * rates[k]
    w = frames.clip_velocity_floats(q, (w0, w1, w2), limb, ndir, holds)
    hinges._rates(nax, n, d, cs[1], jac)
    # least squares; near gimbal lock, where it would ask for huge rates, damped
    _solve_rates(jac, w, n, _EXACT_DAMPING, out)
    big = (_RATE_BOUND * _RATE_BOUND) * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    norm2 = 0.0
    for k in range(n):
        norm2 += out[k] * out[k]
    if norm2 > big:
        _solve_rates(jac, w, n, _DAMPING, out)


def _solve_rates(jac, w, n, damping, out):
    """``(J^T J + damping) x = J^T w`` into ``out``, by elimination written out for
    ``n`` of 2 or 3 (symmetric positive definite: no pivoting)."""
    j0 = (jac[0, 0], jac[1, 0], jac[2, 0])
    j1 = (jac[0, 1], jac[1, 1], jac[2, 1])
    a00 = hinges._dot3(j0, j0) + damping
    a01 = hinges._dot3(j0, j1)
    a11 = hinges._dot3(j1, j1) + damping
    b0, b1 = hinges._dot3(j0, w), hinges._dot3(j1, w)
    if n == 2:
        f = a01 / a00
        x1 = (b1 - f * b0) / (a11 - f * a01)
        out[0], out[1] = (b0 - a01 * x1) / a00, x1
        return
    j2 = (jac[0, 2], jac[1, 2], jac[2, 2])
    a02, a12 = hinges._dot3(j0, j2), hinges._dot3(j1, j2)
    a22 = hinges._dot3(j2, j2) + damping
    b2 = hinges._dot3(j2, w)
    f1, f2 = a01 / a00, a02 / a00
    a11, a12, b1 = a11 - f1 * a01, a12 - f1 * a02, b1 - f1 * b0
    a22, b2 = a22 - f2 * a02, b2 - f2 * b0
    f = a12 / a11
    a22, b2 = a22 - f * a12, b2 - f * b1
    x2 = b2 / a22
    x1 = (b1 - a12 * x2) / a11
    out[0], out[1], out[2] = (b0 - a01 * x1 - a02 * x2) / a00, x1, x2


def _valid(cj: CompositeJoint, t: np.ndarray):
    """The orientation at angles ``t`` if the limiter accepts it, else None."""
    c = cj.chain
    q = hinges._compose(c._nax, c.size, c._d, t)
    return q if cj.limit.correct_one(q) is None else None


def bind(model: mujoco.MjModel, names: Sequence[str], limiter, *, limb_axis=None, neutral=None):
    """A :class:`CompositeJoint` for the hinges ``names`` of ``model``.

    Raises:
        CompositeJointError: fewer than 2 or more than 3 names, a repeated name, an
            unknown joint, a joint that is not a hinge, hinges not on one chain (or with
            another rotational joint between them).
    """
    from .attach import _custom_numeric, _inferred_limb_axis, limiter_axis

    names = tuple(names)
    ids = _hinge_ids(model, names)
    ordered = tuple(_joint_name(model, j) for j in ids)
    between = [_link(model, a, b) for a, b in zip(ids[:-1], ids[1:], strict=True)]
    ref = np.array([model.qpos0[model.jnt_qposadr[j]] for j in ids])
    limited = np.array([bool(model.jnt_limited[j]) for j in ids])
    rng = np.array([model.jnt_range[j] for j in ids])
    lower = np.where(limited, rng[:, 0] - ref, -np.inf)
    upper = np.where(limited, rng[:, 1] - ref, np.inf)
    chain = HingeChain(
        np.array([model.jnt_axis[j] for j in ids]), between=between, lower=lower, upper=upper
    )
    label = group_name(ordered)
    la = _per_group(limb_axis, names, ordered)
    if la is None:
        la = _custom_numeric(model, f"jointlimit:{label}:limb_axis", 3)
    if la is None:
        la = _inferred_limb_axis(model, ids[-1])
    if la is None:
        la = limiter_axis(limiter)
    nq = _per_group(neutral, names, ordered)
    if nq is None:
        nq = _custom_numeric(model, f"jointlimit:{label}:neutral", 4)
    if nq is None:
        # the middle of each limited hinge's range (an unlimited hinge's is its reference)
        nq = chain.compose(_mid_range(limited, lower, upper))
    limit = JointLimit(label, limiter, la, nq)
    cj = CompositeJoint(
        hinges=ordered,
        chain=chain,
        limit=limit,
        qadr=np.array([model.jnt_qposadr[j] for j in ids]),
        vadr=np.array([model.jnt_dofadr[j] for j in ids]),
        ref=ref,
    )
    centre = chain.nearest(limit.neutral, near=_mid_range(limited, lower, upper))
    if _valid(cj, centre) is not None:
        cj.centre = centre
    return cj


def _mid_range(limited, lower, upper):
    """Each limited hinge's mid-range angle, 0 (its reference) for an unlimited one."""
    return 0.5 * (np.where(limited, lower, 0.0) + np.where(limited, upper, 0.0))


def _per_group(value, names, ordered):
    if value is None:
        return None
    if isinstance(value, Mapping):
        for key in (names, ordered, group_name(names), group_name(ordered)):
            if key in value:
                return value[key]
        return None
    return value


def find_shoulders(model: mujoco.MjModel) -> list[tuple[str, ...]]:
    """The model's shoulder groups: consecutive hinges along one chain whose names
    contain ``shoulder`` or ``humerus`` (dm_control's and gymnasium's humanoids,
    the CMU humanoid, Menagerie's H1/G1 arms), 2 or 3 per group.

    Raises:
        CompositeJointError: no such group in the model.
    """
    found: list[list[int]] = []
    for j in range(model.njnt):
        name = _joint_name(model, j).lower()
        if model.jnt_type[j] != _HINGE or not any(w in name for w in _SHOULDER_WORDS):
            continue
        if found and len(found[-1]) < hinges.MAX_HINGES:
            try:
                _link(model, found[-1][-1], j)
            except CompositeJointError:
                pass
            else:
                found[-1].append(j)
                continue
        found.append([j])
    groups = [tuple(_joint_name(model, j) for j in g) for g in found if len(g) >= 2]
    if not groups:
        raise CompositeJointError(
            "no shoulder groups found (2-3 hinges on one chain named *shoulder* or "
            f"*humerus*); the model's hinges: {', '.join(hinge_joints(model)) or 'none'}"
        )
    return groups


# ------------------------------------------------------------ JointLimits' engines
def split_pairs(model: mujoco.MjModel, pairs: list) -> tuple[list, list]:
    """``(name, limiter)`` pairs split into ball joints and groups of hinges
    (``"shoulders"`` expanded)."""
    balls, groups = [], []
    for name, lim in pairs:
        for item in split_names(model, [name]):
            (groups if isinstance(item, tuple) else balls).append((item, lim))
    return balls, groups


def bind_all(model, groups: list, *, limb_axis=None, neutral=None) -> list[CompositeJoint]:
    """:func:`bind` for each ``(names, limiter)``; a hinge may be in one group only."""
    out = [bind(model, g, lim, limb_axis=limb_axis, neutral=neutral) for g, lim in groups]
    seen: dict[str, str] = {}
    for cj in out:
        for h in cj.hinges:
            if h in seen:
                raise CompositeJointError(
                    f"hinge {h!r} is in two composite joints ({seen[h]!r} and {cj.name!r})"
                )
            seen[h] = cj.name
    return out


def _engine(limits):
    """The compiled engine of ``limits``' composite joints (built on first use), or None
    where ``limits`` runs the python engine or a group's limiter has no kernel."""
    eng = getattr(limits, "_groups_engine", None)
    if eng is None and limits.engine == "numba":
        from . import kernels
        from .hinge_kernels import CompiledGroups

        if not all(kernels.supported(cj.limiter) for cj in limits.composites):
            return None  # a limiter the kernels do not implement: the Python path

        m = limits.model
        eng = CompiledGroups(limits.composites, limits.clip_velocity, m.nq, m.nv)
        limits._groups_engine = eng
    return eng


_COMPILED_ERRORS = {
    1: "has non-finite hinge angles; the simulation diverged before the correction",
    3: "got a non-finite orientation from its limiter",
    4: "has non-finite hinge rates",
}


#: Above this, the compiled engines' error code is a composite joint's
#: (:data:`jointlimit.runtime.hinge_kernels.GROUP_ERROR`, kept equal by a test).
GROUP_ERROR = 1 << 40


def compiled_callback_error(limits, encoded: int, t: float) -> JointLimitError:
    """The error of a composite joint that the compiled callback recorded."""
    eng = _engine(limits)
    where = f"t={t:g}, in the compiled callback; that step was left uncorrected"
    return _compiled_error(limits, eng, encoded - GROUP_ERROR, where)


def _compiled_error(limits, eng, code: int, where: str) -> JointLimitError:
    row, group, err = eng.decode(code)
    what = _COMPILED_ERRORS.get(err, f"failed with error code {err}")
    at = where.format(row=row)
    return JointLimitError(f"joint {limits.composites[group].name!r} {what} ({at})")


def apply(limits, data, checked) -> int:
    """:meth:`JointLimits.apply`'s corrections of ball joints and groups (``checked``:
    the admitted ``(data, qpos address, qvel address)``): every joint checked before
    anything is written; the number of joints moved."""
    eng = getattr(limits, "_groups_engine", None) or _engine(limits)
    if eng is not None:  # one compiled call for the groups and the ball joints
        ball = limits._descriptor_addr if limits.joints else 0
        # kept for the next calls, which JointLimits.apply makes itself
        limits._groups_call = (eng.apply_all_ptrs, ball, eng.descriptor_addr)
        n = eng.apply_all_ptrs(ball, eng.descriptor_addr, checked[1], checked[2])
        if n < 0:
            raise_apply_error(limits, data, n)
        return n
    writes = prepare(limits, data)
    if limits._kernel_params is not None:
        moved = limits._kernels.apply_ptrs(limits._descriptor_addr, checked[1], checked[2])
        if moved < 0:
            limits._raise_kernel_error(data, -moved)
    else:
        moved = limits._apply_python(data)
    return moved + commit(writes, data)


def raise_apply_error(limits, data, n: int) -> None:
    """Raise the error of a negative :func:`hinge_kernels.apply_all_ptrs` result."""
    if -n > GROUP_ERROR:
        eng = _engine(limits)
        where = f"t={data.time:g}; nothing was written"
        raise _compiled_error(limits, eng, -n - GROUP_ERROR, where)
    limits._raise_kernel_error(data, -n)


def prepare(limits, data):
    """Every group's correction of one ``MjData`` by the Python path, checked; nothing
    written."""
    writes = []
    for cj in limits.composites:
        out = cj.correct_one(data.qpos, data.qvel, limits.clip_velocity, data.time)
        if out is not None:
            writes.append((cj, *out))
    return writes


def commit(writes, data) -> int:
    """Write :func:`prepare`'s corrections; return how many groups moved."""
    for cj, angles, rates in writes:
        data.qpos[cj.qadr] = angles
        if rates is not None:
            data.qvel[cj.vadr] = rates
    return len(writes)


def prepare_batch(limits, qpos: np.ndarray, qvel) -> tuple:
    """:func:`prepare` for each simulation row: ``(moved (nsim, ngroups), writes)``."""
    eng = _engine(limits)
    if eng is not None:
        clip = limits.clip_velocity and qvel is not None
        v = qvel if qvel is not None else np.zeros((len(qpos), limits.model.nv))
        code = eng.correct(qpos, v, clip)
        if code:
            raise _compiled_error(limits, eng, code, "simulation {row}; nothing was written")
        return eng.moved.astype(bool), (eng, v)
    moved = np.zeros((len(qpos), len(limits.composites)), dtype=bool)
    writes = []
    clip = limits.clip_velocity and qvel is not None
    for s in range(len(qpos)):
        row_v = qvel[s] if qvel is not None else None
        for i, cj in enumerate(limits.composites):
            try:
                out = cj.correct_one(qpos[s], row_v, clip, math.nan)
            except JointLimitError as exc:
                raise JointLimitError(f"simulation {s}: {exc} (nothing was written)") from None
            if out is not None:
                writes.append((s, cj, *out))
                moved[s, i] = True
    return moved, writes


def commit_batch(limits, pending, moved_balls: np.ndarray, qpos, qvel) -> np.ndarray:
    """Write :func:`prepare_batch`'s corrections; the ball joints' ``moved`` columns
    followed by the groups'."""
    if pending is None:
        return moved_balls
    moved, writes = pending
    if isinstance(writes, tuple):  # the compiled engine's
        eng, v = writes
        eng.write(qpos, v)
    else:
        for s, cj, angles, rates in writes:
            qpos[s, cj.qadr] = angles
            if rates is not None:
                qvel[s, cj.vadr] = rates
    limits.corrections += int(moved.sum())
    return np.concatenate([moved_balls, moved], axis=1)
