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
4. velocities as for a ball joint: ``qvel`` is kept across the position correction (a
   ball joint keeps its angular velocity, a group its hinge rates), then the outward
   rate at the corrected orientation is removed, adding no kinetic energy (below).

Velocities (step 4). At the corrected angles the limb's angular velocity (first frame)
is ``w = sum_i c_i rate_i`` (``c_i``: hinge ``i``'s axis turned by the hinges before
it), so the ball joint's outward swing rate ``k . w`` (:func:`frames.clip_velocity_floats`:
``k = d x u``, ``d`` the limb direction, ``u`` the unit tangent away from the neutral
direction) is ``g . qvel`` with ``g_i = c_i . k`` on the group's dofs and 0 elsewhere,
and a twist-holding limiter's twist rate ``d . w`` is ``h . qvel`` with ``h_i = c_i . d``
(:func:`constraint_rows`). The new velocity is the nearest one in the kinetic-energy
metric ``|x|_M^2 = x^T M x`` (``M`` the joint-space mass matrix) with ``g . v' <= 0``
(and ``h . v' = 0``) for every group corrected in that step (:func:`project_rates`). For
one row that is ``v' = v - M^-1 g lambda``, ``lambda = max(g . v, 0) / (g^T M^-1 g)``,
and the kinetic energy ``E(v) = v^T M v / 2`` falls by exactly ``(g . v)^2 / (2 g^T M^-1
g)``. In general ``v' = v - M^-1 G^T lambda`` (``G`` the rows) and, with ``A = G M^-1
G^T`` and ``b = G v``,

    E(v') = E(v) + D(lambda),   D(lambda) = lambda^T A lambda / 2 - b^T lambda,

so any ``lambda`` with ``D(lambda) <= D(0) = 0`` adds no energy. The multipliers come from
block Gauss-Seidel on ``D`` (a group's swing and twist rows at a time, each block
minimised exactly over ``lambda_swing >= 0``, ``lambda_twist`` free): every step lowers
``D`` or leaves it, starting from 0, so ``E(v') <= E(v)`` however many sweeps run (to
rounding); at convergence (one step for one group, a few sweeps for groups that the
mass matrix couples) ``lambda`` is the KKT point: ``g . v' <= 0``, ``h . v' = 0``, and
``v'`` is the nearest such velocity in the energy metric.

Every dof may change, not only the group's: ``M^-1 g`` is the response of the whole tree
to an impulse on the group's dofs, which is what the joint's own constraint (MuJoCo's
hinge limits, a torque between two bodies) does: it pushes the torso back as it stops
the arm. Changing only the group's dofs cannot promise the energy: with ``v`` chosen so
that the group's momentum ``(M v)_group`` is zero and ``g . v > 0``, any change of the
group's rates alone raises ``v^T M v``.

Ball joints take the same rule where the mass matrix is there (:meth:`JointLimits.apply`
on one ``MjData``, both dispatchers): a ball joint's rates are its angular velocity in
the child frame, and its rows are the outward axis and the limb axis seen from there
(:func:`ball_rows`). Every joint corrected in a step, groups first and then ball joints,
is one entry of the same projection. The state batches (``apply_batch``, the JAX path)
have no ``MjData``: there ball joints keep the joint-local clip
(:func:`jointlimit.geometry.frames.clip_velocity`), and the groups' projection runs
after it.

``M`` is the one MuJoCo keeps in ``MjData`` (``M`` and its factor ``qLD``, through
``mj_solveM``): after ``mj_step`` that of the step's start, in the control callback that
of the current positions, and what ``mj_energyVel`` measures the energy with, so the
guarantee holds in that metric exactly. ``apply_batch`` has no ``MjData``: it builds
``M`` at each corrected row's positions before the correction (``mj_kinematics``,
``mj_comPos``, ``mj_tendon``, ``mj_makeM``, ``mj_factorM`` on a scratch ``MjData``), as
``apply`` after ``mj_forward`` would have it. An ``MjData`` that was never stepped or
forwarded has no mass matrix yet (its factor is zero): there the rows are projected in
the plain metric of the group's rates (``v' = v - g lambda``, ``lambda = max(g . v, 0) /
(g . g)``), which removes the outward rate but promises no energy (there is none to
measure: ``mj_energyVel`` reads 0).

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
:func:`constraint_rows`, :func:`project_rates`) and agree bit for bit. The numba
engine's :meth:`JointLimits.apply` is one compiled call by address for groups and ball joints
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
from ..geometry.arrays import real_array
from ..geometry.hinges import HingeChain
from ..som.limiter import limiter_problem
from .attach import JointLimit, JointLimitError, LimitsSetupTypeError, check_model, joint_id
from .status import BAD_ANSWER, MAX_RATE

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
#: A composite joint's error codes, which both engines return (the compiled one
#: encoded: :mod:`jointlimit.runtime.hinge_kernels`); :data:`GROUP_ERRORS` words them.
ERR_ANGLES, ERR_ORIENTATION, ERR_RATES = 1, 3, 4
#: Largest hinge angle (radians, less the hinge's ``qpos0``) a correction takes: past
#: it (about 160 million turns) float spacing exceeds 1e-7 rad and the angle says little
#: of the orientation, as a simulation that diverged leaves it.
MAX_HINGE_ANGLE = 1e9
_HINGE = mujoco.mjtJoint.mjJNT_HINGE
_SLIDE = mujoco.mjtJoint.mjJNT_SLIDE
_SHOULDER_WORDS = ("shoulder", "humerus")
#: Most block Gauss-Seidel sweeps of :func:`project_rates` (each one lowers the
#: kinetic energy or leaves it; one group needs one, two shoulders a handful).
PGS_SWEEPS = 64
# a sweep that changes no multiplier by more than this (relative) ends the solve
_PGS_TOL = 1e-14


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


_JOINT_OBJ = mujoco.mjtObj.mjOBJ_JOINT


def split_names(model: mujoco.MjModel, names) -> list:
    """``names`` with ``"shoulders"`` expanded (:func:`find_shoulders`) and every group
    (``"a+b"`` or a sequence) as a tuple of stripped hinge names. A string that is a
    joint's own name is that joint, whatever it holds (MJCF allows a ball joint named
    ``shoulders`` or ``a+b``)."""
    out = []
    for name in names:
        if isinstance(name, str) and mujoco.mj_name2id(model, _JOINT_OBJ, name) >= 0:
            out.append(name)
        elif isinstance(name, str) and name.strip() == "shoulders":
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
    label = "+".join(n if isinstance(n, str) else repr(n) for n in names)
    if not 2 <= len(names) <= hinges.MAX_HINGES:
        raise CompositeJointError(
            f"composite joint {label!r}: a group takes 2 or 3 hinges; got {len(names)}"
        )
    for name in names:
        if not isinstance(name, str):
            raise CompositeJointError(
                f"composite joint {label!r}: hinge names must be strings; got {name!r}"
            )
    twice = [n for i, n in enumerate(names) if n in names[:i]]
    if twice:
        raise CompositeJointError(f"composite joint {label!r} names joint {twice[0]!r} twice")
    ids = []
    kinds = {v: k.removeprefix("mjJNT_").lower() for k, v in mujoco.mjtJoint.__members__.items()}
    for name in names:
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
        q = real_array(qpos, f"joint {self.name!r}: qpos", JointLimitError, what="numbers")
        if q.ndim < 1 or q.shape[-1] <= int(np.max(self.qadr)):
            raise JointLimitError(
                f"joint {self.name!r}: qpos must have a trailing axis of the model's nq (its "
                f"hinges are at qpos[{', '.join(str(int(a)) for a in self.qadr)}]); got shape "
                f"{q.shape}"
            )
        return q[..., self.qadr] - self.ref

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

    def correct_one(self, qpos, qvel, clip_velocity: bool, where: str):
        """The corrected ``(angles + ref, rows)`` of one simulation, or None if the
        limiter accepts the current orientation (``rows``: the ``(2, 3)`` velocity rows
        of :func:`constraint_rows`, None without ``clip_velocity``). Nothing is
        written. ``where`` ends an error's message, as the compiled engine's
        (``"t=0.5; nothing was written"``)."""
        ang = [float(qpos[a]) for a in self.qadr]
        t0 = np.array(ang) - self.ref
        if not all(abs(v) <= MAX_HINGE_ANGLE for v in t0):  # NaN too
            raise self._error(ERR_ANGLES, where)
        c, lim = self.chain, self.limit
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
            raise self._error(ERR_ORIENTATION, where)
        rows = None
        if clip_velocity:
            r = [float(qvel[v]) for v in self.vadr]
            if not all(abs(v) <= MAX_RATE for v in r):  # finite, not diverged
                raise self._error(ERR_RATES, where)
            rows = np.zeros((2, 3))
            ndir = tuple(lim.neutral_direction.tolist())
            constraint_rows(c._nax, c.size, cs[1], q, limb, ndir, lim.holds_twist, rows)
        return new + self.ref, rows

    def _error(self, code: int, where: str) -> JointLimitError:
        """The error :data:`GROUP_ERRORS` words for ``code``, as both engines raise it."""
        return JointLimitError(f"joint {self.name!r} {GROUP_ERRORS[code]} ({where})")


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


def constraint_rows(nax, n, cs, q, limb, ndir, holds, rows):
    """The velocity rows of step 4 (module docstring) at the corrected angles (``cs``
    their half angles, ``q`` their orientation), into ``rows`` (2 x 3, zeroed by the
    caller): ``rows[0, k] = c_k . k`` (the outward swing rate per unit rate of hinge
    ``k``; all 0 where the limb points along the neutral direction) and, for a
    twist-holding limiter, ``rows[1, k] = c_k . d`` (the twist rate). ``d``, ``u`` and
    ``k`` as :func:`frames.clip_velocity_floats` has them."""
    f = hinges._factor(nax, 0, cs[0, 0], cs[0, 1])
    c0 = hinges._axis(nax, 0)
    c1 = quat.rotate_floats(f, hinges._axis(nax, 1))
    c2 = c1
    if n == 3:
        f = quat.mul_floats(f, hinges._factor(nax, 1, cs[1, 0], cs[1, 1]))
        c2 = quat.rotate_floats(f, hinges._axis(nax, 2))
    d, k, outward = frames.rate_axes_floats(q, limb, ndir)
    if outward:
        rows[0, 0], rows[0, 1] = hinges._dot3(c0, k), hinges._dot3(c1, k)
        if n == 3:
            rows[0, 2] = hinges._dot3(c2, k)
    if holds:
        rows[1, 0], rows[1, 1] = hinges._dot3(c0, d), hinges._dot3(c1, d)
        if n == 3:
            rows[1, 2] = hinges._dot3(c2, d)


def ball_rows(q, limb, ndir, holds, rows):
    """:func:`constraint_rows` of a ball joint at its corrected orientation ``q`` (4
    floats): its rates are the angular velocity in the child frame, ``w_parent = R(q)
    w``, so the outward swing rate ``k . w_parent`` is ``(R(q)^T k) . w`` and the twist
    rate ``d . w_parent`` is ``limb . w``. ``rows`` (2 x 3) zeroed by the caller."""
    _, k, outward = frames.rate_axes_floats(q, limb, ndir)
    if outward:
        gx, gy, gz = quat.rotate_floats((q[0], -q[1], -q[2], -q[3]), k)
        rows[0, 0], rows[0, 1], rows[0, 2] = gx, gy, gz
    if holds:
        rows[1, 0], rows[1, 1], rows[1, 2] = limb[0], limb[1], limb[2]


def project_work(ngroups, nv):
    """Floats of scratch :func:`project_rates` takes for ``ngroups`` groups and ``nv``
    dofs: ``M^-1`` of each of the up to ``2 ngroups`` rows, their matrix and
    multipliers."""
    m = 2 * ngroups
    return m * nv + m * m + 3 * m


def project_rates(v, rows, va, moved, ng, solve, ctx, work):
    """Step 4 of the module docstring for one simulation: ``v`` (its ``qvel``, ``nv``
    floats) projected in place onto ``rows[g, 0] . v <= 0`` and ``rows[g, 1] . v = 0``
    (where not all zero) for every group ``g`` with ``moved[g]``, nearest in the metric
    of the mass matrix. ``rows (ng, 2, 3)``: :func:`constraint_rows`' of each group;
    ``va (ng, 4)`` int: each group's hinge count and dof addresses; ``solve(ctx, x,
    y)``: ``x = M^-1 y`` (called with ``x`` and ``y`` one array; ``x`` all 0 where the
    mass matrix is not there: then the plain metric of the rates is used); ``work``:
    :func:`project_work` floats.

    One solve per row (``M^-1 row_p``, kept), none after the multipliers: ``v' = v -
    sum_p lambda_p M^-1 row_p``. Returns 0 (nothing to remove), the number of sweeps,
    or minus it where the plain metric was used."""
    nv = v.shape[0]
    m = 0
    mmax = 2 * ng
    a0 = mmax * nv  # work: the rows' solves (mmax x nv), then a (mmax x mmax), then
    b0 = a0 + mmax * mmax  # lam, r0, idx
    lam, r0, idx = (
        work[b0 : b0 + mmax],
        work[b0 + mmax : b0 + 2 * mmax],
        work[b0 + 2 * mmax : b0 + 3 * mmax],
    )
    active = False
    for g in range(ng):
        if not moved[g]:
            continue
        n = va[g, 0]
        for kind in range(2):
            nonzero, r = False, 0.0
            for i in range(n):
                c = rows[g, kind, i]
                nonzero = nonzero or c != 0.0
                r += c * v[va[g, 1 + i]]
            if nonzero:
                idx[m], r0[m], lam[m] = 2.0 * g + kind, r, 0.0
                if r > 0.0 or (kind == 1 and r != 0.0):
                    active = True
                m += 1
    if not active:
        return 0
    # x_p = M^-1 row_p in work[p nv : (p + 1) nv]; a[j, p] = row_j . x_p
    metric = True
    for p in range(m):
        gp, kp = int(idx[p]) // 2, int(idx[p]) % 2
        x = work[p * nv : (p + 1) * nv]
        for i in range(nv):
            x[i] = 0.0
        for i in range(va[gp, 0]):
            x[va[gp, 1 + i]] = rows[gp, kp, i]
        solve(ctx, x, x)
        for j in range(m):
            gj, kj = int(idx[j]) // 2, int(idx[j]) % 2
            s = 0.0
            for i in range(va[gj, 0]):
                s += rows[gj, kj, i] * x[va[gj, 1 + i]]
            work[a0 + j * mmax + p] = s
        app = work[a0 + p * mmax + p]
        if not (app > 0.0 and math.isfinite(app)):
            metric = False
            break
    if not metric:  # no mass matrix: the rates' own metric (groups share no dof)
        for j in range(m):
            gj, kj = int(idx[j]) // 2, int(idx[j]) % 2
            for p in range(m):
                gp, kp = int(idx[p]) // 2, int(idx[p]) % 2
                s = 0.0
                if gp == gj:
                    for i in range(va[gj, 0]):
                        s += rows[gj, kj, i] * rows[gp, kp, i]
                work[a0 + j * mmax + p] = s
    scale = 0.0
    for j in range(m):
        scale = max(scale, abs(r0[j]))
    # block Gauss-Seidel on the multipliers, a group's rows at a time, each block
    # minimised exactly (a swing row's lambda >= 0, a twist row's free)
    one_block = m == 1 or (m == 2 and int(idx[1]) // 2 == int(idx[0]) // 2)  # exact at once
    sweeps = 0
    for _ in range(PGS_SWEEPS):
        sweeps += 1
        change = 0.0
        j = 0
        while j < m:
            pair = j + 1 < m and int(idx[j + 1]) // 2 == int(idx[j]) // 2
            change = max(change, _block_step(work, a0, mmax, m, j, pair, idx, r0, lam))
            j += 2 if pair else 1
        if change <= _PGS_TOL * scale or one_block:
            break
    if not metric:  # v -= sum_j lambda_j row_j
        for j in range(m):
            gj, kj = int(idx[j]) // 2, int(idx[j]) % 2
            for i in range(va[gj, 0]):
                v[va[gj, 1 + i]] -= lam[j] * rows[gj, kj, i]
        return -sweeps
    # v -= sum_p lambda_p M^-1 row_p
    for i in range(nv):
        s = lam[0] * work[i]
        for p in range(1, m):
            s += lam[p] * work[p * nv + i]
        v[i] -= s
    return sweeps


def _residual(work, a0, mmax, m, j, r0, lam):
    r = r0[j]
    for p in range(m):
        r -= work[a0 + j * mmax + p] * lam[p]
    return r


def _block_step(work, a0, mmax, m, j, pair, idx, r0, lam):
    """One exact block step of :func:`project_rates`' solve: row ``j`` alone, or rows
    ``j`` (a swing row, lambda >= 0) and ``j + 1`` (its group's twist row) together.
    Returns the largest rate change."""
    ajj = work[a0 + j * mmax + j]
    rj = _residual(work, a0, mmax, m, j, r0, lam)
    if not pair:
        if not ajj > 0.0:
            return 0.0
        new = lam[j] + rj / ajj
        if int(idx[j]) % 2 == 0 and new < 0.0:
            new = 0.0
        change = abs(new - lam[j]) * ajj
        lam[j] = new
        return change
    k = j + 1
    akk, ajk = work[a0 + k * mmax + k], work[a0 + j * mmax + k]
    rk = _residual(work, a0, mmax, m, k, r0, lam)
    det = ajj * akk - ajk * ajk
    dj = dk = 0.0
    if det > 1e-12 * ajj * akk:  # both rows active, if the swing's lambda stays >= 0
        dj = (akk * rj - ajk * rk) / det
        dk = (ajj * rk - ajk * rj) / det
    if not det > 1e-12 * ajj * akk or lam[j] + dj < 0.0:
        # the swing row released (or the rows parallel: the twist row alone after the
        # swing row's own step)
        dj = -lam[j]
        if not det > 1e-12 * ajj * akk and ajj > 0.0:
            dj = max(rj / ajj, -lam[j])
        dk = (rk - ajk * dj) / akk if akk > 0.0 else 0.0
    lam[j] += dj
    lam[k] += dk
    return max(abs(dj) * ajj, abs(dk) * akk)


def _python_solve(ctx, x, y):
    """``x = M^-1 y`` with ``ctx = (model, data)``'s factor (``mj_solveM``)."""
    mujoco.mj_solveM(ctx[0], ctx[1], x.reshape(1, -1), y.reshape(1, -1))


def tree_dofs(composites, ball_vadr) -> np.ndarray:
    """``va`` of :func:`project_rates` for the groups and then the ball joints (first
    dof addresses ``ball_vadr``) projected together: ``(ngroups + nballs, 4)`` int64,
    each entry's dof count and addresses (a ball joint's three rates)."""
    va = np.zeros((len(composites) + len(ball_vadr), 4), dtype=np.int64)
    for g, cj in enumerate(composites):
        va[g, 0] = cj.chain.size
        va[g, 1 : 1 + cj.chain.size] = cj.vadr
    for j, a in enumerate(ball_vadr):
        va[len(composites) + j] = (3, a, a + 1, a + 2)
    return va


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
            another rotational joint between them), two consecutive hinges about
            parallel axes.
    """
    from .attach import _custom_numeric, _inferred_limb_axis, limiter_axis

    names = tuple(names)
    ids = _hinge_ids(model, names)
    ordered = tuple(_joint_name(model, j) for j in ids)
    problem = limiter_problem(limiter)
    if problem:
        raise LimitsSetupTypeError(f"composite joint {group_name(ordered)!r}: {problem}")
    between = [_link(model, a, b) for a, b in zip(ids[:-1], ids[1:], strict=True)]
    ref = np.array([model.qpos0[model.jnt_qposadr[j]] for j in ids])
    limited = np.array([bool(model.jnt_limited[j]) for j in ids])
    rng = np.array([model.jnt_range[j] for j in ids])
    for k in range(len(ids)):
        if limited[k] and not np.all(np.isfinite(rng[k])):
            raise CompositeJointError(
                f"composite joint {group_name(ordered)!r}: hinge {ordered[k]!r} is limited "
                f"but its range {rng[k].tolist()} is not finite"
            )
    lower = np.where(limited, rng[:, 0] - ref, -np.inf)
    upper = np.where(limited, rng[:, 1] - ref, np.inf)
    chain = HingeChain(
        np.array([model.jnt_axis[j] for j in ids]), between=between, lower=lower, upper=upper
    )
    nax = chain.first_frame_axes
    for k in range(1, len(ids)):  # (consecutive axes stay parallel at every angle)
        if np.linalg.norm(np.cross(nax[k - 1], nax[k])) < 1e-6:
            raise CompositeJointError(
                f"hinges {ordered[k - 1]!r} and {ordered[k]!r} turn about parallel axes: "
                "together they are one hinge, and the group cannot aim the limb"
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


def key_hinges(key) -> frozenset | None:
    """The hinges a key of a per-joint mapping (``limb_axis=``, ``neutral=``) names: a
    ``"a+b"`` string or a sequence of names, in any order (None for another key)."""
    if isinstance(key, str) and "+" in key:
        return frozenset(s.strip() for s in key.split("+"))
    if isinstance(key, (tuple, list)):
        return frozenset(key)
    return None


def _per_group(value, names, ordered):
    if value is None:
        return None
    if isinstance(value, Mapping):
        for key, v in value.items():
            if key_hinges(key) == frozenset(ordered):
                return v
        return None
    return value


def find_shoulders(model: mujoco.MjModel) -> list[tuple[str, ...]]:
    """The model's shoulder groups: consecutive hinges along one chain whose names
    contain ``shoulder`` or ``humerus`` (dm_control's and gymnasium's humanoids,
    the CMU humanoid, Menagerie's H1/G1 arms), 2 or 3 per group.

    Raises:
        CompositeJointError: no such group in the model.
    """
    check_model(model)
    found: list[list[int]] = []
    for j in range(model.njnt):
        name = _joint_name(model, j).lower()
        if model.jnt_type[j] != _HINGE or not any(w in name for w in _SHOULDER_WORDS):
            continue
        if found:
            try:
                _link(model, found[-1][-1], j)
            except CompositeJointError:
                pass
            else:
                if len(found[-1]) == hinges.MAX_HINGES:  # not one orientation's hinges
                    chain = ", ".join(repr(_joint_name(model, i)) for i in [*found[-1], j])
                    raise CompositeJointError(
                        f"shoulder hinges {chain} follow one another on one chain: more "
                        f"than the {hinges.MAX_HINGES} a composite joint takes; name the "
                        "groups to govern (a+b+c)"
                    )
                found[-1].append(j)
                continue
        found.append([j])
    groups = [tuple(_joint_name(model, j) for j in g) for g in found if len(g) >= 2]
    if not groups:
        balls = [
            _joint_name(model, j)
            for j in range(model.njnt)
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL
        ]
        hint = (
            f"; its ball joints ({', '.join(balls)}) are governed by name or by 'all'"
            if balls
            else ""
        )
        raise CompositeJointError(
            "no shoulder groups found (2-3 hinges on one chain named *shoulder* or "
            f"*humerus*); the model's hinges: {', '.join(hinge_joints(model)) or 'none'}"
            f"{hint}"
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
            if h in seen and seen[h] == cj.name:
                raise CompositeJointError(f"composite joint {cj.name!r} is named twice")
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
        from . import hinge_kernels, kernels

        if not all(kernels.supported(cj.limiter) for cj in limits.composites):
            return None  # a limiter the kernels do not implement: the Python path

        if not hinge_kernels.HAS_SOLVE:
            return None  # no MuJoCo library to call mj_solveM from compiled code
        eng = hinge_kernels.CompiledGroups(
            limits.composites, limits.clip_velocity, limits.model, limits._vadr
        )
        eng.ball_addr = limits._descriptor_addr if limits.joints else 0
        limits._groups_engine = eng
    return eng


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
    what = GROUP_ERRORS.get(err, f"failed with error code {err}")
    at = where.format(row=row)
    return JointLimitError(f"joint {limits.composites[group].name!r} {what} ({at})")


GROUP_ERRORS = {
    ERR_ANGLES: (
        f"has hinge angles that are not finite or past ±{MAX_HINGE_ANGLE:g} rad; the "
        "simulation diverged before the correction"
    ),
    ERR_ORIENTATION: f"got a {BAD_ANSWER}",
    ERR_RATES: f"has non-finite hinge rates, or rates over {MAX_RATE:g} rad/s",
}


def apply(limits, data, checked) -> int:
    """:meth:`JointLimits.apply`'s corrections of ball joints and groups (``checked``:
    the admitted ``(data, qpos address, qvel address)``): every joint checked before
    anything is written; the number of joints moved."""
    eng = getattr(limits, "_groups_engine", None) or _engine(limits)
    if eng is not None:  # one compiled call for the groups and the ball joints
        # kept for the next calls, which JointLimits.apply makes itself
        limits._groups_call = (eng.apply_all_ptrs, eng.ball_addr, eng.descriptor_addr)
        n = eng.apply_all_ptrs(eng.ball_addr, eng.descriptor_addr, *checked[1:4])
        if n < 0:
            raise_apply_error(limits, data, n)
        return n
    writes = prepare(limits, data)
    if limits._kernel_params is not None:
        moved = limits._kernels.apply_ptrs(limits._descriptor_addr, checked[1], checked[2])
        if moved < 0:
            limits._raise_kernel_error(data, -moved)
        balls = limits._kernel_moved() if moved and limits._ball_tree is not None else ()
    else:
        moved, balls = limits._apply_python(data, project=False)
    return moved + commit(limits, writes, data, balls)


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
    where = f"t={data.time:g}; nothing was written"
    for g, cj in enumerate(limits.composites):
        out = cj.correct_one(data.qpos, data.qvel, limits.clip_velocity, where)
        if out is not None:
            writes.append((g, cj, *out))
    return writes


def project_velocities(limits, qvel, writes, model, data, balls=(), qpos=None) -> None:
    """:func:`project_rates` of one simulation's ``writes`` (``(group, cj, angles,
    rows)``) and of the ball joints ``balls`` (indices into ``limits.joints``, at their
    corrected orientations in ``qpos``), together, on ``qvel`` with ``data``'s mass
    matrix: the rows and their order are those of the compiled engine
    (:func:`jointlimit.runtime.hinge_kernels._project_all`), so the two agree bit for
    bit."""
    ng, nb = len(limits.composites), (len(limits.joints) if len(balls) else 0)
    rows = np.zeros((ng + nb, 2, 3))
    moved = np.zeros(ng + nb, dtype=np.int64)
    for g, _, _, r in writes:
        rows[g], moved[g] = r, 1
    for j in balls:
        jl, qa = limits.joints[j], limits._qadr[j]
        q = tuple(float(v) for v in qpos[qa : qa + 4])
        f = jl.frame
        ball_rows(q, f.limb_floats, f.neutral_direction_floats, jl.holds_twist, rows[ng + j])
        moved[ng + j] = 1
    work = np.empty(project_work(ng + nb, model.nv))
    va = tree_dofs(limits.composites, limits._vadr[:nb])
    project_rates(qvel, rows, va, moved, ng + nb, _python_solve, (model, data), work)


def commit(limits, writes, data, balls=()) -> int:
    """Write :func:`prepare`'s corrections (angles, then the velocity projection of
    step 4 with ``data``'s mass matrix, the ball joints ``balls`` that moved with the
    groups); return how many groups moved."""
    for _, cj, angles, _ in writes:
        data.qpos[cj.qadr] = angles
    if limits.clip_velocity and (writes or len(balls)):
        project_velocities(limits, data.qvel, writes, limits.model, data, balls, data.qpos)
    return len(writes)


def prepare_batch(limits, qpos: np.ndarray, qvel) -> tuple:
    """:func:`prepare` for each simulation row: ``(moved (nsim, ngroups), writes)``."""
    eng = _engine(limits)
    clip = limits.clip_velocity and qvel is not None
    if eng is not None:
        v = qvel if qvel is not None else np.zeros((len(qpos), limits.model.nv))
        code = eng.correct(qpos, v, clip)
        if code:
            raise _compiled_error(limits, eng, code, "simulation {row}; nothing was written")
        moved = eng.moved.astype(bool)
        writes = [
            (s, [(g, limits.composites[g], None, eng.out_v[s, g]) for g in np.flatnonzero(row)])
            for s, row in enumerate(moved)
            if row.any()
        ]
        return moved, (eng, writes, _before(qpos, writes, clip))
    moved = np.zeros((len(qpos), len(limits.composites)), dtype=bool)
    writes = []
    for s in range(len(qpos)):
        row_v = qvel[s] if qvel is not None else None
        row = []
        where = f"simulation {s}; nothing was written"
        for g, cj in enumerate(limits.composites):
            out = cj.correct_one(qpos[s], row_v, clip, where)
            if out is not None:
                row.append((g, cj, *out))
                moved[s, g] = True
        if row:
            writes.append((s, row))
    return moved, (None, writes, _before(qpos, writes, clip))


def _before(qpos, writes, clip: bool):
    """The positions before the correction of the rows whose velocities step 4
    projects (their mass matrix is built from them), or None."""
    return {s: qpos[s].copy() for s, _ in writes} if clip else None


def commit_batch(limits, pending, moved_balls: np.ndarray, qpos, qvel) -> np.ndarray:
    """Write :func:`prepare_batch`'s corrections; the ball joints' ``moved`` columns
    followed by the groups'."""
    if pending is None:
        return moved_balls
    moved, (eng, writes, before) = pending
    if eng is not None:  # the compiled engine's angles
        eng.write(qpos)
    else:
        for s, row in writes:
            for _, cj, angles, _ in row:
                qpos[s, cj.qadr] = angles
    if before is not None:
        m = limits.model
        scratch = mujoco.MjData(m)
        for s, row in writes:
            _mass_matrix(m, scratch, before[s])
            project_velocities(limits, qvel[s], row, m, scratch)
    limits.corrections += int(moved.sum())
    return np.concatenate([moved_balls, moved], axis=1)


def _mass_matrix(model, data, qpos) -> None:
    """``data``'s mass matrix and its factor at ``qpos`` (what ``mj_forward`` computes
    of them, without the rest of the step)."""
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_tendon(model, data)
    mujoco.mj_makeM(model, data)
    mujoco.mj_factorM(model, data)
