"""Seeded scenarios that drive the governed ball joints through generalised forces.

A scenario is made by a factory registered in :data:`SCENARIOS`::

    drive = SCENARIOS["random_swings"](joints, half_angle_deg=45, steps=2000, dt=0.002,
                                       rng=np.random.default_rng(seed))
    tau = drive(k, q, omega)   # (J, 3) torques in each joint's child frame

``joints`` are :class:`jointlimit.runtime.attach.JointLimit` objects (for their limb axis and
neutral direction), ``q`` the joints' orientations ``(J, 4)`` and ``omega`` their
angular velocities ``(J, 3)`` (child frame, as MuJoCo's ``qvel``). Every random draw is
made up front from ``rng``, so a seed gives the same pushes and targets whichever limiter
is being compared; only the state-feedback part depends on the simulation.

The torques go into ``data.qfrc_applied`` at the joints' dofs, so scenarios run on any
model, with or without actuators.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from ..errors import ExperimentError
from ..geometry import quaternion as quat
from ..geometry.cone import orthonormal_basis
from ..runtime.attach import JointLimit

__all__ = [
    "SCENARIOS",
    "DEFAULT_SCENARIOS",
    "Registry",
    "Drive",
    "scaled_drive",
    "mobility",
    "FEEDBACK_BOUNDS",
    "STIFFEST_KP",
    "STIFFEST_KD",
    "TORQUE_CAP",
    "SPEED_CAP",
]

Drive = Callable[[int, np.ndarray, np.ndarray], np.ndarray]

#: The stiffest feedback gains of the drives (``random_swings``' PD, on the shipped arm),
#: which :func:`~jointlimit.experiments.setups.drive_scales` keeps stable.
STIFFEST_KP = 120.0
STIFFEST_KD = 6.0
#: The largest torque a drive puts on a joint, N m on the shipped arm (times the joint's
#: factor elsewhere): about 1800 rad/s^2 on the arm's shoulder, 2.8 times the most any
#: scenario asks there (360 N m), so a feedback that runs away is bounded.
TORQUE_CAP = 1000.0
#: The fastest a driven joint turns, radians per time step, before the drive brakes it
#: (with the damping gain :data:`STIFFEST_KD` on the excess): 2.3 times the most any
#: scenario reaches on the arm (66 rad/s, 0.13 rad a step), so never there. Faster, a
#: light chain's passive links whip and the explicit step turns unstable.
SPEED_CAP = 0.3

#: Bounds on the drives' feedback per time step, ``kd dt / I`` and ``kp dt^2 / I`` (see
#: :func:`~jointlimit.experiments.setups.drive_scales`), by integrator: half of where
#: the integration turns unstable.
FEEDBACK_BOUNDS = {
    int(mujoco.mjtIntegrator.mjINT_EULER): (1.0, 1.0),
    int(mujoco.mjtIntegrator.mjINT_IMPLICIT): (1.0, 1.0),
    int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST): (1.0, 1.0),
    int(mujoco.mjtIntegrator.mjINT_RK4): (1.3, 1.69),
}


def over(top: float, den: float) -> float:
    """``top / den`` for a bound's non-negative denominator: inf where it is 0 (nothing
    to bound, or a tiny timestep's product below the smallest float)."""
    return top / den if den > 0.0 else math.inf


def _damps_implicitly(model: mujoco.MjModel) -> bool:
    """Whether the model's integrator takes the dofs' damping into the step's inertia."""
    integ = model.opt.integrator
    return integ != mujoco.mjtIntegrator.mjINT_RK4 and not (
        integ == mujoco.mjtIntegrator.mjINT_EULER
        and model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    )


#: Largest condition number of a model's mass matrix the scenarios take: past it,
#: its inverse (their drive scales) is rounding noise.
MAX_INERTIA_CONDITION = 1e12


class NoHandError(ExperimentError):
    """A model whose limb has no body away from the joint for the assistive-dressing
    scenario's spring to pull (the command line adds the model and its own advice)."""


class SingularInertiaError(ExperimentError):
    """A model whose mass matrix has no inverse at ``qpos0`` (MuJoCo compiles such
    models, warning that the inertia matrix is too close to singular)."""


def mobility(model: mujoco.MjModel) -> np.ndarray:
    """``(nv, nv)`` the inverse of the inertia that one step of the model's integrator
    meets at ``qpos0``: ``(M + dt D)^-1`` with ``D`` the dofs' damping where the
    integrator takes damping implicitly (Euler unless disabled, implicit, implicitfast),
    ``M^-1`` for RK4. Its diagonal is each dof's *apparent* inverse inertia with every
    other dof free (a free root, the rest of the chain): ``1 / mobility[d, d] <= dof_M0[d]``."""
    d = mujoco.MjData(model)
    d.qpos[:] = model.qpos0
    mujoco.mj_forward(model, d)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, d, full)
    if _damps_implicitly(model):
        full[np.diag_indices(model.nv)] += model.opt.timestep * model.dof_damping
    try:
        if np.linalg.cond(full) < MAX_INERTIA_CONDITION:
            return np.linalg.inv(full)
    except np.linalg.LinAlgError:
        pass
    raise SingularInertiaError(
        "the model's mass matrix at qpos0 is singular (a dof that moves no inertia, such "
        "as a hinge and a ball joint in one body with no armature): give the bodies "
        "inertia or the dofs armature"
    )


class Registry(dict):
    """Name -> scenario factory, filled with the :meth:`add` decorator."""

    def add(self, name: str, doc: str):
        def deco(factory):
            factory.summary = doc
            self[name] = factory
            return factory

        return deco

    def get_factory(self, name: str):
        if name not in self:
            raise ExperimentError(f"unknown scenario {name!r}; choose from {sorted(self)}")
        return self[name]


SCENARIOS = Registry()


class _Geometry:
    """Neutral directions and tangent bases of the governed joints."""

    def __init__(self, joints: Sequence[JointLimit]):
        self.limb = np.stack([j.limb_axis for j in joints])
        self.n = np.stack([j.neutral_direction for j in joints])
        basis = [orthonormal_basis(n) for n in self.n]
        self.e1 = np.stack([b[0] for b in basis])
        self.e2 = np.stack([b[1] for b in basis])

    def direction(self, theta, azimuth) -> np.ndarray:
        """``(..., J, 3)`` limb directions at swing ``theta`` and ``azimuth`` (radians)."""
        theta = np.asarray(theta)[..., None]
        az = np.asarray(azimuth)[..., None]
        return np.cos(theta) * self.n + np.sin(theta) * (
            np.cos(az) * self.e1 + np.sin(az) * self.e2
        )

    def limb_direction(self, q) -> np.ndarray:
        """``(J, 3)`` limb directions (parent frame) of orientations ``q (J, 4)``."""
        return quat.rotate(q, self.limb)


def _swing_pd(geo: _Geometry, q, omega, target, kp: float, kd: float) -> np.ndarray:
    """Child-frame torque steering each limb toward its ``target`` direction (J, 3)."""
    d = geo.limb_direction(q)
    w = quat.rotate(q, omega)  # parent frame
    axis = quat.cross(d, target)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.arctan2(s, np.sum(d * target, axis=-1, keepdims=True))
    err = np.where(s > 1e-9, axis / np.where(s > 1e-9, s, 1.0) * angle, 0.0)
    tau = kp * err - kd * w
    return quat.rotate(quat.conjugate(q), tau)


def _outward_angles(half_angle_deg: float, lo: float, hi: float, size, rng) -> np.ndarray:
    h = np.deg2rad(half_angle_deg)
    return np.clip(h + np.deg2rad(rng.uniform(lo, hi, size=size)), 0.0, np.deg2rad(170.0))


@SCENARIOS.add(
    "random_swings",
    "random target poses 15-60° past the limit, switched every "
    "0.3-0.6 s, tracked by a stiff PD, plus random torque impulses",
)
def random_swings(joints, *, half_angle_deg, steps, dt, rng):
    geo = _Geometry(joints)
    nj = len(joints)
    # A schedule of targets: switch times and target directions per joint.
    durations = rng.uniform(0.3, 0.6, size=int(steps * dt / 0.3) + 2)
    # (clipped before the cast: a tiny timestep takes the switch steps past int64)
    switch = np.minimum(np.cumsum(durations) / dt, steps).astype(int)
    thetas = _outward_angles(half_angle_deg, 15.0, 60.0, (len(switch), nj), rng)
    az = rng.uniform(-np.pi, np.pi, size=(len(switch), nj))
    targets = geo.direction(thetas, az)  # (S, J, 3)
    segment = np.searchsorted(switch, np.arange(steps), side="right")
    # Impulses: on average one every 0.5 s, 40 ms long, 60 N m, random direction.
    impulse = np.zeros((steps, nj, 3))
    starts = np.flatnonzero(rng.random(steps) < dt / 0.5)
    for s in starts:
        v = rng.normal(size=(nj, 3))
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        impulse[s : s + int(0.04 / dt)] += 60.0 * v

    def drive(k, q, omega):
        return (
            _swing_pd(geo, q, omega, targets[segment[k]], kp=STIFFEST_KP, kd=STIFFEST_KD)
            + impulse[k]
        )

    return drive


@SCENARIOS.add("held_push", "a constant 30 N m torque pushing each limb outward, held")
def held_push(joints, *, half_angle_deg, steps, dt, rng):
    geo = _Geometry(joints)
    az = rng.uniform(-np.pi, np.pi, size=len(joints))
    target = geo.direction(np.full(len(joints), np.deg2rad(150.0)), az)

    def drive(k, q, omega):
        d = geo.limb_direction(q)
        axis = quat.cross(d, target)
        s = np.linalg.norm(axis, axis=-1, keepdims=True)
        tau = 30.0 * axis / np.maximum(s, 1e-9)
        return quat.rotate(quat.conjugate(q), tau) - 2.0 * omega

    return drive


@SCENARIOS.add(
    "boundary_sweep",
    "a target circling the cone 5° outside its rim, one turn per 4 s, tracked by a PD",
)
def boundary_sweep(joints, *, half_angle_deg, steps, dt, rng):
    geo = _Geometry(joints)
    phase = rng.uniform(-np.pi, np.pi, size=len(joints))
    theta = np.deg2rad(min(half_angle_deg + 5.0, 170.0))
    t = np.arange(steps) * dt
    targets = geo.direction(
        np.full((steps, len(joints)), theta), phase + 2 * np.pi * t[:, None] / 4.0
    )

    def drive(k, q, omega):
        return _swing_pd(geo, q, omega, targets[k], kp=80.0, kd=5.0)

    return drive


@SCENARIOS.add(
    "random_torques",
    "large random torques (up to 80 N m, any direction, twist "
    "included), resampled every 50 ms, with gravity",
)
def random_torques(joints, *, half_angle_deg, steps, dt, rng):
    hold = max(1, int(0.05 / dt))
    n = -(-steps // hold)
    tau = rng.uniform(-80.0, 80.0, size=(n, len(joints), 3))

    def drive(k, q, omega):
        return tau[k // hold] - 0.5 * omega

    return drive


def scaled_drive(drive: Drive, scale, dt: float | None = None) -> Drive:
    """``drive`` with each joint's torques multiplied by ``scale (J,)`` (the setups'
    :func:`~jointlimit.experiments.setups.drive_scales`: the joint's inertia over the
    shipped arm's shoulder's, capped for the time step). The drives' gains and torques
    are written for that arm; scaled so, they give every limb its accelerations. Each
    joint's torque is first bounded to :data:`TORQUE_CAP` (its norm; so, scaled, to a
    bound relative to the joint's inertia), which no scenario reaches on the arm; given
    the time step ``dt``, a joint turning faster than :data:`SPEED_CAP` radians a step is
    braked (``STIFFEST_KD`` times the excess speed, within the stable feedback)."""
    s = np.asarray(scale, dtype=np.float64)[:, None]
    top = None if dt is None else SPEED_CAP / float(dt)

    def scaled(k, q, omega):
        tau = drive(k, q, omega)
        norm = np.linalg.norm(tau, axis=-1, keepdims=True)
        if np.any(norm > TORQUE_CAP):  # (never on the arm: its drives stay well below)
            tau = tau * np.minimum(1.0, TORQUE_CAP / np.where(norm > 0, norm, 1.0))
        if top is not None:
            speed = np.linalg.norm(omega, axis=-1, keepdims=True)
            if np.any(speed > top):  # (never on the arm either)
                over = np.maximum(speed - top, 0.0) / np.where(speed > 0, speed, 1.0)
                tau = tau - STIFFEST_KD * over * omega
        return tau if np.all(s == 1.0) else s * tau

    scaled.unscaled = drive
    return scaled


#: Least distance (m) from the shoulder joint to the hand that assistive_dressing pulls.
MIN_REACH = 1e-6


def _chain_leaf(model, body: int) -> int:
    """The deepest body below ``body`` (the hand of an arm), first in body order on ties."""
    depth = {body: 0}
    best = body
    for b in range(body + 1, model.nbody):
        p = int(model.body_parentid[b])
        if p in depth:
            depth[b] = depth[p] + 1
            if depth[b] > depth[best]:
                best = b
    return best


@SCENARIOS.add(
    "assistive_dressing",
    "a robot pulls the hand through a sleeve-dressing path "
    "(forward and up, then out and back) with a soft spring, 4 s, with gravity",
)
def assistive_dressing(joints, *, half_angle_deg, steps, dt, rng, model, data):
    """The robot is a driven spring on the hand: ``F = k (target - hand) - c v`` turned into
    generalised forces by the hand's Jacobian, so it acts on the whole arm (any model).
    The first governed joint is the shoulder; its deepest descendant body is the hand
    (the spring pulls its origin, or its centre of mass where the origin sits on the
    joint)."""
    import mujoco

    first = joints[0].joint.split("+")[0]  # a composite joint "a+b": its first hinge
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, first)
    body = int(model.jnt_bodyid[j])
    hand = _chain_leaf(model, body)
    mujoco.mj_forward(model, data)
    shoulder = data.xanchor[j].copy()
    # the spring pulls the hand body's origin, or its centre of mass where the origin
    # sits on the joint (a limb of one body: a point there moves nothing)
    at_com = not float(np.linalg.norm(data.xpos[hand] - shoulder)) > MIN_REACH
    points = data.xipos if at_com else data.xpos
    jac_of = mujoco.mj_jacBodyCom if at_com else mujoco.mj_jacBody
    start = points[hand].copy()
    reach = float(np.linalg.norm(start - shoulder))
    if not reach > MIN_REACH:
        names = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, hand) or f"#{hand}"
        raise NoHandError(
            f"assistive_dressing: joint {first!r} moves no mass away from it (its deepest "
            f"body, {names!r}, has its origin and centre of mass on the joint), so there "
            "is no hand for the dressing spring to pull; give the limb a body away from "
            "the joint"
        )
    # Waypoints from the neutral limb direction (in the parent's frame, turned to world):
    # a dressing motion lifts the arm 100 degrees from it, then swings it 110 degrees
    # out and back, past any plausible shoulder cone, and lowers it.
    parent = int(model.body_parentid[body])
    rot = data.xmat[parent].reshape(3, 3)
    geo = _Geometry(joints)
    down = np.array([0.0, 0.0, -1.0])
    forward_up = rot @ geo.direction(np.deg2rad(100.0), 0.0)[0]
    out_back = rot @ geo.direction(np.deg2rad(110.0), np.deg2rad(120.0))[0]
    way = np.array(
        [
            start,
            shoulder + reach * forward_up,
            shoulder + reach * out_back,
            shoulder + reach * (0.5 * out_back + 0.5 * down),
        ]
    )
    t_way = np.array([0.0, 1.5, 3.0, 4.0]) * (steps * dt / 4.0)
    t = np.arange(steps) * dt
    targets = np.stack([np.interp(t, t_way, way[:, i]) for i in range(3)], axis=-1)
    jacp = np.zeros((3, model.nv))
    # The spring acts through the rotational joints from the shoulder to the hand only
    # (a free root and slides are left to themselves). Where the shoulder's parent
    # moves (a free or jointed torso), the path and the hand's velocity are taken in
    # the parent's frame, so the spring is one between torso and hand, not a pull from
    # the world that joint torques alone cannot answer. It is lowered where the time
    # step could not integrate it: the hand's mobility under forces on those dofs,
    # ``mu = lambda_max(J W J^T)`` (``W`` the :func:`mobility` there), keeps
    # ``c mu dt`` and ``k mu dt^2`` within :data:`FEEDBACK_BOUNDS` (the shipped arm:
    # its torso welded, everything as written).
    below = np.zeros(model.nbody, dtype=bool)
    below[body] = True
    for b in range(body + 1, model.nbody):
        below[b] = below[model.body_parentid[b]]
    own = below[model.dof_bodyid] & np.isin(
        model.jnt_type[model.dof_jntid],
        (mujoco.mjtJoint.mjJNT_BALL, mujoco.mjtJoint.mjJNT_HINGE),
    )
    carried = False  # does the shoulder's parent move?
    b = parent
    while b > 0:
        carried |= bool(model.body_dofnum[b]) or bool(model.body_mocapid[b] >= 0)
        b = int(model.body_parentid[b])
    local = (targets - data.xpos[parent]) @ rot  # the path in the parent's frame
    jac_of(model, data, jacp, None, hand)
    jm = jacp[:, own]
    mu = float(np.linalg.eigvalsh(jm @ mobility(model)[np.ix_(own, own)] @ jm.T)[-1])
    b_max, a_max = FEEDBACK_BOUNDS[int(model.opt.integrator)]
    k_spring, c_damp = 300.0, 30.0
    if mu > 0:
        s = min(1.0, over(b_max, c_damp * mu * dt), over(a_max, k_spring * mu * dt * dt))
        k_spring, c_damp = s * k_spring, s * c_damp

    # The same bound at the current state (a slide that runs out lengthens the lever),
    # and the pull bounded by the spring stretched twice the reach plus its damping at
    # SPEED_CAP: neither binds on the shipped arm.
    full = np.zeros((model.nv, model.nv))
    unit = np.eye(model.nv)[:, own]
    pull_max = 2.0 * k_spring * reach + c_damp * reach * SPEED_CAP / dt

    def bounded(force):
        mujoco.mj_fullM(model, data, full)
        if _damps_implicitly(model):
            full[np.diag_indices(model.nv)] += dt * model.dof_damping
        jm = jacp[:, own]
        mu = float(np.linalg.eigvalsh(jm @ np.linalg.solve(full, unit)[own] @ jm.T)[-1])
        s = 1.0
        if mu > 0:
            s = min(1.0, over(b_max, c_damp * mu * dt), over(a_max, k_spring * mu * dt * dt))
        norm = float(np.linalg.norm(force))
        if s * norm > pull_max:
            s = pull_max / norm
        return force if s >= 1.0 else s * force

    def drive(k, q, omega):
        jac_of(model, data, jacp, None, hand)
        if own.all() and not carried:  # every dof turns the arm, from a fixed torso
            v = jacp @ data.qvel
            force = k_spring * (targets[k] - points[hand]) - c_damp * v
            return jacp.T @ bounded(force)
        v = jacp[:, own] @ data.qvel[own]
        target = targets[k]
        if carried:
            target = data.xpos[parent] + data.xmat[parent].reshape(3, 3) @ local[k]
        force = k_spring * (target - points[hand]) - c_damp * v
        return np.where(own, jacp.T @ bounded(force), 0.0)

    drive.hand_body = hand
    drive.targets = targets
    drive.spring = (k_spring, c_damp)
    return drive


assistive_dressing.needs_data = True

DEFAULT_SCENARIOS = (
    "random_swings",
    "held_push",
    "boundary_sweep",
    "random_torques",
    "assistive_dressing",
)
