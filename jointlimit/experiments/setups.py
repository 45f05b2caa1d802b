"""The limiters a comparison runs, each as a ready model plus what corrects it.

Names (:data:`LIMITERS`): ``none``; ``mujoco`` (the same model with MuJoCo's own
ball-joint limit, ``limited="true" range="0 h"``; ball joints only, composite joints are
refused); ``cone`` (the exact analytic swing
cone); ``swingtwist`` (the analytic swing-twist limit,
:class:`~jointlimit.geometry.swingtwist.SwingTwistLimit`: by default the cone's
half-angle about both swing axes and the whole twist range); ``som_discrete``,
``som_average``, ``som_weighted``, ``som_geometric`` (a saved map answering with that
method and 2 runner-up nodes, in ``bisect`` mode).

By default the analytic cone and the maps limit the *swing* and leave twist free (the
maps judge the swing part of ``q = swing * twist``), since the metrics are about the
limb's direction and a simulated ball joint twists; ``twist="zero"`` gives the paper's
whole-quaternion model to all of them.

MuJoCo's limit bounds the *total* rotation angle of the joint from its reference
orientation, twist included, and it is soft (a constraint with solref/solimp). To centre
it on the cone, the ``mujoco`` setup rotates the child body's frame by the neutral
orientation ``N`` (so that the joint's zero is the cone's centre) and maps its ``qpos``
back (``q = N q'``) for every measurement, so all setups are measured in one frame.
"""

from __future__ import annotations

import dataclasses
import errno
import math
import os
import re
import stat
from pathlib import Path

import mujoco
import numpy as np

from ..errors import Error, ExperimentError
from ..files import MAX_TEXT_BYTES, note_input, shown_name
from ..geometry import quaternion as quat
from ..geometry.cone import SwingCone
from ..runtime.attach import JointLimits, compiling, joint_id
from ..som.limiter import FREE_TWIST_TOL_DEG, SOMLimiter, limiter_axis, max_node_twist_deg
from ..som.maps import load_map, models_dir
from ..som.network import SOM
from ..som.output import OutputSpec
from .scenarios import (
    FEEDBACK_BOUNDS,
    STIFFEST_KD,
    STIFFEST_KP,
    SingularInertiaError,
    _damps_implicitly,
    mobility,
    over,
)

__all__ = [
    "LIMITERS",
    "SOM_METHODS",
    "LimiterNotApplicable",
    "ModelError",
    "Setup",
    "build_setup",
    "arm_model_path",
    "load_spec",
]

SOM_METHODS = {
    "som_discrete": "discrete",
    "som_average": "average",
    "som_weighted": "weighted",
    "som_geometric": "geometric",
}
LIMITERS = ("none", "mujoco", "cone", "swingtwist", *SOM_METHODS)


class ModelError(Error, ValueError):
    """A model file MuJoCo cannot load, or whose joints cannot take the limiter asked."""


class LimiterNotApplicable(ModelError):
    """A limiter that has nothing to limit on the joints asked (``mujoco`` on composite
    joints): a caller running a default set of limiters may leave it out."""


def arm_model_path() -> Path:
    """The shipped MJCF arm."""
    return models_dir() / "arm.xml"


def load_spec(model: str | Path) -> mujoco.MjSpec:
    """An ``MjSpec`` from an MJCF file, with a clear error for a missing or bad file."""
    path = Path(model)
    if not path.is_file():
        raise FileNotFoundError(errno.ENOENT, "no such model file", str(path))
    try:  # a name of bytes that are not UTF-8 (legal on Linux) reaches Python escaped
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        raise ModelError(
            f"{shown_name(path)}: MuJoCo cannot open a file whose name is not valid UTF-8; "
            "rename it"
        ) from None
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except ValueError as exc:
        raise ModelError(f"{path}: MuJoCo could not parse the model: {_one_line(exc)}") from None
    for used in _model_files(spec, path):  # an output of the command must not replace them
        note_input(used)
    return spec


_INCLUDE = re.compile(r"""<include\s[^>]*?\bfile\s*=\s*["']([^"']+)["']""")
_COMMENT = re.compile(r"<!--.*?-->", re.DOTALL)
_MAX_MODEL_FILES = 10000


def _model_files(spec: mujoco.MjSpec, path: Path) -> list[Path]:
    """The files MuJoCo reads for the model at ``path``: the MJCF file, those it
    includes, and its textures, meshes, height fields and skins (relative names taken
    from the model's folder and ``texturedir``/``meshdir``, as MuJoCo does)."""
    files, todo = [path], [path]
    while todo:  # <include file=...>, relative to the folder of the file that names it
        here = todo.pop()
        text = _xml_text(here)
        for name in _INCLUDE.findall(_COMMENT.sub("", text)):  # (not those commented out)
            inc = Path(name) if Path(name).is_absolute() else here.parent / name
            if inc not in files and len(files) < _MAX_MODEL_FILES:
                files.append(inc)
                todo.append(inc)
    base = path.parent
    for items, folder in (
        (spec.textures, spec.compiler.texturedir),
        (spec.meshes, spec.compiler.meshdir),
        (spec.hfields, spec.compiler.meshdir),
        (spec.skins, spec.compiler.meshdir),
    ):
        for item in items:
            names = [getattr(item, "file", "")] + list(getattr(item, "cubefiles", None) or [])
            for name in names:
                if name:
                    p = Path(name)
                    files.append(p if p.is_absolute() else base / folder / p)
    return files


def _xml_text(path: Path) -> str:
    """The text of an MJCF file MuJoCo has read, or "" for anything else: a FIFO or a
    device (reading would block or never end), a file past the size of text files."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_TEXT_BYTES:
            return ""
        with open(path, "rb") as f:
            return f.read(MAX_TEXT_BYTES).decode("utf-8", errors="replace")
    except OSError:
        return ""


def _one_line(exc: Exception) -> str:
    """MuJoCo's message on one line (its XML errors span several)."""
    return " ".join(str(exc).split())


def _compile(spec: mujoco.MjSpec, path) -> mujoco.MjModel:
    try:
        with compiling():
            model = spec.compile()
    except ValueError as exc:
        raise ModelError(f"{path}: MuJoCo could not compile the model: {_one_line(exc)}") from None
    dt = float(model.opt.timestep)
    if not (math.isfinite(dt) and dt > 0.0):  # MuJoCo compiles these; a run cannot use them
        raise ModelError(f"{path}: the model's timestep is {dt:g}; a simulation needs one > 0")
    # MuJoCo compiles these too, and a run's first step (or the drive's inertia test)
    # then fails far from the cause
    for field, what in _DOF_FIELDS:
        v = np.asarray(getattr(model, field))
        bad = np.flatnonzero(~(np.isfinite(v) & (v >= 0.0)))
        if len(bad):
            i = int(bad[0])
            raise ModelError(
                f"{path}: dof {i} (joint {_dof_joint(model, i)!r}) has {what} {v[i]:g}; "
                "a simulation needs a finite value >= 0"
            )
    return model


#: Per-dof values a simulation needs finite and non-negative: (MjModel field, words).
_DOF_FIELDS = (
    ("dof_damping", "damping"),
    ("dof_armature", "armature"),
    ("dof_frictionloss", "frictionloss"),
)


def _dof_joint(model: mujoco.MjModel, dof: int) -> str:
    jid = int(model.dof_jntid[dof])
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, jid) or f"#{jid}"


@dataclasses.dataclass(eq=False)
class Setup:
    """A model ready to simulate with one limiter.

    Attributes:
        name: the limiter's name.
        model: the compiled model (for ``mujoco``, with the joint limit added).
        limits: what corrects the joints after each step (None for ``none``/``mujoco``).
        geometry: the governed joints on the *original* model (frames, truth cone).
        offsets: ``(J, 4)`` rotations ``N`` with ``q = N q'`` from this model's ``qpos``
            to the original joint orientation (identity but for ``mujoco``).
        cone: the analytic cone that is the ground truth of every metric.
    """

    name: str
    model: mujoco.MjModel
    limits: JointLimits | None
    geometry: JointLimits
    offsets: np.ndarray
    cone: SwingCone

    def __post_init__(self):
        #: composite joints (groups of hinges), governed after the ball joints
        self.composites = list(getattr(self.geometry, "composites", []))
        nb = len(self.geometry.joints) - len(self.composites)
        ids = [joint_id(self.model, n) for n in self.geometry.joint_names[:nb]]
        self.qadr = np.array([self.model.jnt_qposadr[j] for j in ids], dtype=int)
        self.vadr = np.array([self.model.jnt_dofadr[j] for j in ids], dtype=int)
        self._qidx = self.qadr[:, None] + np.arange(4)
        self._vidx = self.vadr[:, None] + np.arange(3)
        #: (J,) factor of each governed joint's drive torques (:func:`drive_scales`), from
        #: the original model, so that every limiter's run gets the same drives
        self.drive_scale = drive_scales(self.geometry.model, self._vidx, self.composites)

    def joint_quats(self, data: mujoco.MjData) -> np.ndarray:
        """``(J, 4)`` governed joint orientations in the original model's frames."""
        q = data.qpos[self._qidx]
        if self.composites:
            q = np.concatenate([q, [cj.orientation(data.qpos) for cj in self.composites]])
        return quat.multiply(self.offsets, q) if self.name == "mujoco" else q

    def apply_torques(self, data: mujoco.MjData, tau: np.ndarray) -> None:
        """Put ``(J, 3)`` child-frame torques on the governed joints' dofs (a composite
        joint's hinges get ``J^T tau``, the same work)."""
        nb = len(self.qadr)
        data.qfrc_applied[self._vidx] = tau[:nb]
        for cj, t in zip(self.composites, tau[nb:], strict=True):
            data.qfrc_applied[cj.vadr] = cj.torques(data.qpos, t)

    def joint_vels(self, data: mujoco.MjData) -> np.ndarray:
        """``(J, 3)`` angular velocities (child frame, unchanged by the offsets)."""
        w = data.qvel[self._vidx]
        if self.composites:
            w = np.concatenate(
                [w, [cj.angular_velocity(data.qpos, data.qvel) for cj in self.composites]]
            )
        return w

    def dof_index(self) -> np.ndarray:
        return self._vidx

    def drive_limit(self, data: mujoco.MjData) -> float:
        """The factor (at most 1) that keeps the drives' stiffest feedback, with the
        joints' :attr:`drive_scale`, inside the stability bounds of :func:`drive_scales`
        *at the current state* (its inertia ``data.qM``, from the last step): the factors
        are set at the reset pose, and a chain that folds, or a slide that runs out, can
        make a driven mode lighter than it was there. 1 on the shipped arm at every state
        its scenarios reach."""
        if not hasattr(self, "_driven"):
            groups = [*self._vidx, *(np.asarray(cj.vadr, dtype=int) for cj in self.composites)]
            self._driven = np.concatenate(groups) if groups else np.zeros(0, dtype=int)
            self._root = np.sqrt(np.repeat(self.drive_scale, [len(g) for g in groups]))
            self._full = np.zeros((self.model.nv, self.model.nv))
            self._unit = np.zeros((self.model.nv, len(self._driven)))
            self._unit[self._driven, np.arange(len(self._driven))] = 1.0
        if not len(self._driven):
            return 1.0
        m = self.model
        mujoco.mj_fullM(m, data, self._full)
        if _damps_implicitly(m):
            self._full[np.diag_indices(m.nv)] += m.opt.timestep * m.dof_damping
        try:
            w = np.linalg.solve(self._full, self._unit)[self._driven]
        except np.linalg.LinAlgError:
            return 1.0
        lam = float(np.linalg.eigvalsh(self._root[:, None] * w * self._root[None, :])[-1])
        if not np.isfinite(lam) or lam <= 0.0:
            return 1.0
        return _feedback_cap(m, lam, 1.0)


def build_setup(
    name: str,
    model_path,
    *,
    joints="all",
    som: SOM | None = None,
    half_angle_deg: float | None = None,
    twist: str | None = None,
    nodes: int = 2,
    variant: str = "topological",
    limb_axis=None,
    neutral=None,
    swing_deg=None,
    twist_range_deg=None,
) -> Setup:
    """Build one named setup.

    Args:
        name: one of :data:`LIMITERS`.
        model_path: MJCF file.
        joints: ball joints to govern ("all" or names).
        som: the map for the ``som_*`` limiters (default: the shipped map).
        half_angle_deg: the cone's half-angle; default the map's.
        twist: the analytic cone's twist mode (default ``"free"``).
        nodes, variant: runner-up nodes and geometric variant of the ``som_*`` limiters.
        limb_axis, neutral: joint frames (see :class:`jointlimit.runtime.attach.JointLimits`).
        swing_deg, twist_range_deg: the ``swingtwist`` limiter's half-angles about its two
            swing axes (default: the cone's half-angle for both) and twist range (default
            the whole turn), degrees.

    Raises:
        ModelError: a model MuJoCo cannot load, joints or frames that do not fit it;
            (:class:`LimiterNotApplicable`) ``mujoco`` asked for composite joints
            (MuJoCo has no limit of their own).
    """
    if name not in LIMITERS:
        raise ExperimentError(f"unknown limiter {name!r}; choose from {', '.join(LIMITERS)}")
    spec = load_spec(model_path)
    model = _compile(spec, model_path)
    if som is None and (name in SOM_METHODS or half_angle_deg is None):
        som = load_map(models_dir() / "default_map.npz")
    base_cone = som.cone if som is not None and som.cone is not None else SwingCone()
    # The analytic limiter bounds the swing and leaves twist free: the metrics are about
    # the limb's direction, and a twist-holding cone would correct every step's drift.
    cone = SwingCone(
        half_angle_deg if half_angle_deg is not None else base_cone.half_angle_deg,
        base_cone.axis,
        twist or "free",
    )
    try:
        geometry = JointLimits(model, cone, joints=joints, limb_axis=limb_axis, neutral=neutral)
    except ValueError as exc:  # the joints asked for, or their frames, do not fit the model
        raise ModelError(f"{model_path}: {_one_line(exc)}") from None
    if geometry.composites and name == "mujoco":
        raise LimiterNotApplicable(
            f"{model_path}: the mujoco limiter is MuJoCo's own ball-joint limit, which "
            "composite joints "
            f"({', '.join(cj.name for cj in geometry.composites)}) do not have: their "
            "hinges keep their own ranges in every setup, so it would run as 'none'; "
            "limit them with cone, swingtwist or a som_* limiter"
        )
    if geometry.composites:  # one frame per governed joint, composite joints last
        geometry = Governed(geometry)
    offsets = np.stack([quat.identity() for _ in geometry.joints])
    limits = None
    if name == "cone":
        limits = JointLimits(
            model, cone, joints=geometry.joint_names, limb_axis=limb_axis, neutral=neutral
        )
    elif name == "swingtwist":
        from ..geometry.swingtwist import MIN_SWING_DEG, SwingTwistLimit

        h = cone.half_angle_deg
        if swing_deg is None and h < MIN_SWING_DEG:
            raise ExperimentError(
                f"swingtwist takes its swing from the run's {h:g}° cone, below the "
                f"{MIN_SWING_DEG:g}° it needs: a wider cone (--half-angle, or the map's), or "
                "a swing of its own (simulate --swing DEG,DEG)"
            )
        st = SwingTwistLimit(
            (h, h) if swing_deg is None else tuple(swing_deg),
            (-180.0, 180.0) if twist_range_deg is None else tuple(twist_range_deg),
            axis=cone.axis,
        )
        limits = JointLimits(
            model, st, joints=geometry.joint_names, limb_axis=limb_axis, neutral=neutral
        )
    elif name in SOM_METHODS:
        spec_out = OutputSpec(SOM_METHODS[name], nodes, geometric=variant)
        som_twist = cone.twist
        if twist is None and _carries_twist(som):  # learned twist and all: judged whole
            som_twist = "zero"
        lim = SOMLimiter(som, spec_out, mode="bisect", twist=som_twist)
        som_axis, som_neutral = _map_frame(lim, limb_axis, neutral)
        limits = JointLimits(
            model, lim, joints=geometry.joint_names, limb_axis=som_axis, neutral=som_neutral
        )
    elif name == "mujoco":  # ball joints only (composite joints are refused above)
        model, offsets = _with_mujoco_limit(spec, geometry, cone, model_path)
    try:
        return Setup(
            name=name, model=model, limits=limits, geometry=geometry, offsets=offsets, cone=cone
        )
    except SingularInertiaError as exc:  # (the drive scales invert the mass matrix)
        raise ModelError(f"{model_path}: {exc}") from None


def _map_frame(lim: SOMLimiter, limb_axis, neutral):
    """``(limb_axis, neutral)`` a map limiter judges the joints in: the run's, but for a
    map learned from a recording, the joint's orientations as recorded (``simulate
    --log`` writes qpos) about the map's own limb axis, as ``poses --map`` judges them
    and ``train --from`` learned them (the metrics keep the run's frames)."""
    if (lim.som.source or {}).get("kind") != "recorded":
        return limb_axis, neutral
    return limiter_axis(lim), quat.identity()


def _carries_twist(som: SOM) -> bool:
    """Whether the map's nodes carry twist about its axis (learned from whole
    orientations), so that it cannot judge with twist free."""
    axis = SOMLimiter(som, twist="zero").axis
    return max_node_twist_deg(som.weights, axis) > FREE_TWIST_TOL_DEG


def _with_mujoco_limit(spec: mujoco.MjSpec, geometry: JointLimits, cone: SwingCone, path):
    """The model with each governed ball joint limited at the cone's half-angle, its
    zero moved to the joint's neutral orientation."""
    # A body's orientation may be given as euler/axisangle/xyaxes/zaxis (which override
    # its quat) and inside <frame>s; the compiled body_quat is frame * own orientation.
    # Compile once with the bodies' own orientations set to identity to get the frames'.
    m0 = geometry.model
    ids = [m0.jnt_bodyid[joint_id(m0, jl.joint)] for jl in geometry.joints]
    joints = [_spec_joint(spec, m0, jl.joint) for jl in geometry.joints]
    bodies = [_body_of(spec, joint) for joint in joints]
    for body in bodies:
        body.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
        body.quat = quat.identity()
    framed = _compile(spec, path)
    offsets = []
    for jl, joint, body, b in zip(geometry.joints, joints, bodies, ids, strict=True):
        own = quat.multiply(quat.conjugate(framed.body_quat[b]), m0.body_quat[b])
        body.quat = quat.multiply(own, jl.neutral)
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        h = cone.half_angle_deg if spec.compiler.degree else cone.half_angle
        joint.range = [0.0, h]
        offsets.append(jl.neutral)
    model = _compile(spec, path)
    # The original reference pose (qpos0) in the new frame: q' = N* q0.
    for jl, n in zip(geometry.joints, offsets, strict=True):
        j = joint_id(model, jl.joint)
        adr = model.jnt_qposadr[j]
        model.qpos0[adr : adr + 4] = quat.multiply(quat.conjugate(n), model.qpos0[adr : adr + 4])
    return model, np.stack(offsets)


def _spec_joint(spec: mujoco.MjSpec, model: mujoco.MjModel, name: str):
    """The spec's joint of ``model``'s joint ``name`` (``"#id"`` for an unnamed one), by
    its id in the model compiled from ``spec``."""
    j = joint_id(model, name)
    for joint in spec.joints:
        if joint.id == j:
            return joint
    raise ModelError(f"joint {name!r} not found in the model's spec")


def _body_of(spec: mujoco.MjSpec, joint):
    for body in spec.bodies:
        if any(j.id == joint.id for j in body.joints):
            return body
    raise ModelError(f"joint {joint.name or joint.id!r} not found in the model's bodies")


class Governed:
    """The governed joints of a :class:`JointLimits` with composite joints, one frame
    each (what the scenarios and metrics read): the ball joints' :class:`JointLimit`,
    then each composite joint's (named ``"a+b"``).

    Attributes:
        limits: the JointLimits; joints, joint_names, composites, model: as above.
    """

    def __init__(self, limits: JointLimits):
        self.limits = limits
        self.model = limits.model
        self.composites = list(limits.composites)
        self.joints = list(limits.joints) + [cj.limit for cj in self.composites]
        self.joint_names = limits.joint_names


_REFERENCE: list[float] = []


def _swing_inertia(model: mujoco.MjModel, dofs) -> float:
    """A joint's largest diagonal inertia at ``qpos0`` (``dof_M0``, its subtree included):
    about a swing axis for a limb."""
    return float(np.max(model.dof_M0[np.asarray(dofs, dtype=int)]))


def _feedback_cap(model: mujoco.MjModel, lam: float, s: float) -> float:
    """The factor (at most 1) on a drive of factor ``s`` that keeps ``kd dt lam`` and
    ``kp dt^2 lam`` within :data:`FEEDBACK_BOUNDS` (``lam``: an inverse inertia)."""
    b_max, a_max = FEEDBACK_BOUNDS[int(model.opt.integrator)]
    dt = model.opt.timestep
    return min(
        1.0, over(b_max, STIFFEST_KD * s * dt * lam), over(a_max, STIFFEST_KP * s * dt * dt * lam)
    )


def drive_scales(model: mujoco.MjModel, ball_dofs, composites) -> np.ndarray:
    """``(J,)`` factors for the scenarios' torques: each joint's own inertia over the
    shipped arm's shoulder's (``dof_M0``, the subtree it moves included; so a drive gives
    every limb the accelerations it gives the arm; 1 on the arm itself), lowered where the
    model's time step could not integrate the drive's feedback stably.

    The rule. The drives' stiffest feedback (``kp = 120``, ``kd = 6`` on the arm, times the
    factor) is explicit: MuJoCo adds ``qfrc_applied`` to the step as a given force, so with
    ``I`` an inertia the feedback meets, ``a = kp dt^2 / I`` and ``b = kd dt / I`` must lie
    in the integrator's stability region. Semi-implicit Euler (``Euler``, ``implicit``,
    ``implicitfast``: velocity first, then position with the new velocity) is stable for
    ``b < 2`` and ``a < 4 - 2 b``; RK4 for ``|lambda dt| < 2.6`` in the left half-plane,
    and ``|lambda dt| <= max(b, sqrt(a))``. The factor keeps ``b <= 1`` and ``a <= 1``
    (RK4: ``b <= 1.3``, ``a <= 1.69``), half of each bound, for

    * each joint's lightest *apparent* inertia, ``1 / lambda_max`` of :func:`mobility`
      restricted to its dofs (every other dof free: a free root recoils, a chain's other
      links move; joint damping taken implicitly counts as ``dt D``);
    * every joint driven at once: ``lambda_max`` of ``S^1/2 W S^1/2`` with ``W`` the
      mobility on all driven dofs and ``S`` their factors (joints coupled through light
      links); where it is over, all factors are lowered by the same ratio;
    * and, as before, ``kd dt / dof_M0 <= 1`` on each joint's lightest dof.

    The factors are set at the reset pose (the same for every limiter: they are read from
    the original model); :meth:`Setup.drive_limit` checks the coupled bound again at each
    step's inertia and lowers the torques while it is over, and
    :func:`~jointlimit.experiments.scenarios.scaled_drive` bounds each joint's torque
    (``TORQUE_CAP`` times its factor) and brakes a joint turning faster than
    ``SPEED_CAP`` radians a step. The arm's shoulder has ``b = 0.48``, ``a = 0.02`` at
    most, at every state its scenarios reach: its factor stays exactly 1, and none of
    the bounds changes its runs.
    """
    if not _REFERENCE:
        arm = mujoco.MjModel.from_xml_path(str(arm_model_path()))
        _REFERENCE.append(_swing_inertia(arm, arm.jnt_dofadr[0] + np.arange(3)))
    ref = _REFERENCE[0]
    groups = [np.asarray(d, dtype=int) for d in ball_dofs] + [
        np.asarray(cj.vadr, dtype=int) for cj in composites
    ]
    out = np.empty(len(groups))
    if not groups:
        return out
    dt = model.opt.timestep
    b_max, a_max = FEEDBACK_BOUNDS[int(model.opt.integrator)]
    w = mobility(model)

    def cap(lam: float, s: float) -> float:
        return _feedback_cap(model, lam, s)

    for i, dofs in enumerate(groups):
        s = _swing_inertia(model, dofs) / ref
        light = float(np.min(model.dof_M0[dofs]))
        kp, kd = STIFFEST_KP * s, STIFFEST_KD * s
        old = min(1.0, over(light, kd * dt), over(0.1 * light, kp * dt * dt))
        lam = float(np.linalg.eigvalsh(w[np.ix_(dofs, dofs)])[-1])
        out[i] = s * min(old, cap(lam, s))
    if len(groups) > 1:
        dofs = np.concatenate(groups)
        root = np.sqrt(np.repeat(out, [len(g) for g in groups]))
        lam = float(np.linalg.eigvalsh(root[:, None] * w[np.ix_(dofs, dofs)] * root[None, :])[-1])
        out *= cap(lam, 1.0)
    return out
