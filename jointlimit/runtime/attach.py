"""Limiters attached to the ball joints of a MuJoCo model.

:class:`JointLimits` binds one limiter to each governed ball joint of an ``MjModel`` and
corrects the joints' orientations in an ``MjData``, in one of two ways:

* **explicit**: call :meth:`JointLimits.apply` after ``mj_step`` in your own loop (then
  ``mj_forward`` where derived quantities must match the corrected state), or
  :meth:`JointLimits.apply_batch` on the ``(nsim, nq)`` / ``(nsim, nv)`` state of many
  simulations (``mujoco.batch.Batch.bind('qpos')``, rollout states);
* **callback**: ``with limits.attached(): mujoco.mj_step(m, d)`` installs one process-wide
  dispatcher on ``mujoco.set_mjcb_control`` that serves every attached model, calls a
  previously installed callback after the correction, corrects once per step under
  RK4 too, and restores the previous callback when the last attachment ends.
  ``attached(compiled=True)`` installs a C callback instead (:mod:`jointlimit.runtime.ccallback`):
  the same corrections without a Python call per step.

Frames
------
A limiter works in its *map frame*: its limb axis ``a`` (``SwingCone.axis``, or the axis
the map was trained with) and the identity as the centre of the valid set. A joint has
its *limb axis* ``l`` in the child body's frame and a *neutral* orientation ``N`` (the
joint's ``qpos`` at the centre of the cone, in the parent frame). With ``A`` the shortest
rotation taking ``a`` to ``l`` and ``P = N A``, the joint's ``q`` maps to
``q_map = P* q A`` and back as ``q = P q_map A*``: the limb's swing from the neutral
direction ``N l`` is the map's swing from ``a``, and twist about ``l`` is twist about ``a``.
The maths lives in :mod:`jointlimit.geometry.frames` (no MuJoCo); each
:class:`JointLimit` holds its :class:`~jointlimit.geometry.frames.JointFrame` as
``frame``. The limiter's axis and twist mode come from the limiter protocol
(:mod:`jointlimit.som.limiter`: ``axis``, ``holds_twist``).

Defaults: the model's custom numerics ``jointlimit:<joint>:limb_axis`` (3 numbers) and
``jointlimit:<joint>:neutral`` (4, w first) if present (``models/arm.xml`` has them);
otherwise the limb axis points from the joint to the child body's first child body (or
its first geom), and the neutral orientation is the identity.

Velocity
--------
After a correction the joint's angular velocity loses its component that moves the limb
*away from the neutral direction* (the outward swing rate at the boundary), and, for a
limiter that holds twist at zero, its twist rate about the limb. Inward and tangential
motion is kept. Without this a held push would keep feeding velocity into the joint
that every step's correction throws away as position error.

Checks
------
No engine reads or writes an array it has not checked first. An ``MjData`` must belong
to the limits' model (or to a model with the same joints at the same addresses: a copy,
the same file compiled twice); it is checked the first time :meth:`JointLimits.apply`
sees it (the Python dispatcher calls ``apply``), and another model's data raises
:class:`JointLimitError` naming both models' sizes. :meth:`JointLimits.apply_batch`
takes writable float64 NumPy arrays with contiguous rows only, so that the correction
always lands in the caller's arrays. The compiled callback writes only for a
registered model whose ``nq``/``nv`` match (:mod:`jointlimit.runtime.ccallback`). A
failed check of a state is one of the codes of :mod:`jointlimit.runtime.status`, and
every path words it with :func:`jointlimit.runtime.status.message`.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import math
import os
import threading
import warnings
import weakref
from collections.abc import Iterable, Iterator, Mapping, Sequence

import mujoco
import numpy as np

from ..errors import Error, SimulationFailure
from ..geometry import quaternion as quat
from ..geometry.arrays import real_array
from ..geometry.frames import JointFrame
from ..som.limiter import Limiter, SOMLimiter, holds_twist, limiter_axis, limiter_problem
from . import status
from .status import ANSWER_SLACK, AttachError

__all__ = [
    "AttachError",
    "JointLimit",
    "JointLimits",
    "JointLimitError",
    "LimitsSetupError",
    "LimitsSetupTypeError",
    "StateArrayError",
    "StateArrayTypeError",
    "attach",
    "ball_joints",
    "compiling",
    "joint_id",
    "limiter_axis",
    "holds_twist",
]


class JointLimitError(SimulationFailure):
    """A governed joint could not be corrected (non-finite state, failing limiter), or
    an ``MjData`` of another model was handed to the limits."""


class LimitsSetupError(Error, ValueError):
    """Arguments that :class:`JointLimits` cannot govern: an unknown or repeated joint, a
    joint of the wrong type, an unknown engine, a malformed custom numeric."""


class LimitsSetupTypeError(Error, TypeError):
    """An argument of :class:`JointLimits` of the wrong type (the model, the data, a
    limiter that does not implement the limiter protocol)."""


class StateArrayError(Error, ValueError):
    """A state array handed to :meth:`JointLimits.apply_batch` that cannot be corrected
    in place: a wrong shape, read-only, rows that are not contiguous or overlap."""


class StateArrayTypeError(Error, TypeError):
    """A state array handed to :meth:`JointLimits.apply_batch` that is not a NumPy
    float64 array (a list, an int or bool array)."""


def check_model(model) -> None:
    """Raise :class:`LimitsSetupTypeError` unless ``model`` is a ``mujoco.MjModel``."""
    if not isinstance(model, mujoco.MjModel):
        raise LimitsSetupTypeError(f"model must be a mujoco.MjModel; got {type(model).__name__}")


def ball_joints(model: mujoco.MjModel) -> list[str]:
    """Names of the model's ball joints, in joint order (unnamed ones as ``#id``)."""
    check_model(model)
    return [
        _joint_name(model, j)
        for j in range(model.njnt)
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL
    ]


def _joint_name(model, j: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"


def joint_id(model: mujoco.MjModel, name) -> int:
    """The id of the joint called ``name``, or of the *unnamed* joint ``"#<id>"`` (the
    name :func:`ball_joints` gives it); -1 if there is none. ``"#3"`` never means a
    joint that has a name of its own (it is that name or nothing)."""
    if not isinstance(name, str):
        return -1
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if j >= 0 or not name.startswith("#") or not name[1:].isdigit() or not name[1:].isascii():
        return j
    j = int(name[1:])
    unnamed = j < model.njnt and not mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
    return j if unnamed and f"#{j}" == name else -1


def _describe_joints(model) -> str:
    kinds = {v: k.removeprefix("mjJNT_").lower() for k, v in mujoco.mjtJoint.__members__.items()}
    parts = [
        f"{_joint_name(model, j)} ({kinds.get(int(model.jnt_type[j]), '?')})"
        for j in range(model.njnt)
    ]
    return ", ".join(parts) if parts else "no joints"


def _custom_numeric(model, name: str, size: int):
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if i < 0:
        return None
    adr, n = model.numeric_adr[i], model.numeric_size[i]
    if n != size:
        raise LimitsSetupError(f"custom numeric {name!r} has {n} numbers, expected {size}")
    return np.array(model.numeric_data[adr : adr + n], dtype=np.float64)


def _inferred_limb_axis(model, j: int) -> np.ndarray | None:
    body = model.jnt_bodyid[j]
    anchor = model.jnt_pos[j]
    children = np.flatnonzero(model.body_parentid == body)
    children = children[children != body]
    if len(children):
        v = model.body_pos[children[0]] - anchor
    elif model.body_geomnum[body] > 0:
        v = model.geom_pos[model.body_geomadr[body]] - anchor
    else:
        return None
    try:
        return quat.unit_vector(v, name="limb axis")
    except quat.GeometryError:  # the child sits at the joint: no direction to infer
        return None


class _Answers:
    """A limiter's answers, checked: ``correct`` gives the limiter a copy of its input
    (an answer written into the array it was given stays apart from that input) and
    returns a float64 array of the input's shape, with NaN for every answer whose length
    is not 1 within :data:`~jointlimit.runtime.status.ANSWER_SLACK` (each caller refuses
    a non-finite answer, and nothing is written); an answer of another shape or type is
    a :class:`JointLimitError`. Batches stay in float64: a map's ``correct`` would take
    its jitted float32 JAX path for large ones (:data:`~jointlimit.som.limiter.JAX_MIN_BATCH`),
    which would make a simulation's correction depend on how many rows arrive at once
    and leave the Python engine 1e-5 from the compiled one."""

    __slots__ = ("limiter", "joint")

    def __init__(self, limiter, joint: str):
        self.limiter = limiter
        self.joint = joint

    def correct(self, q):
        given = np.array(q, dtype=np.float64)
        if isinstance(self.limiter, SOMLimiter):
            out = self.limiter.correct(given, backend="numpy")
        else:
            out = self.limiter.correct(given)
        arr = real_array(
            out,
            f"joint {self.joint!r}: its limiter's correct() answer ({type(out).__name__})",
            JointLimitError,
            what="an array of quaternions",
        )
        if arr.shape != given.shape:
            raise JointLimitError(
                f"joint {self.joint!r}: its limiter's correct() answered shape "
                f"{arr.shape} for orientations of shape {given.shape}"
            )
        with np.errstate(over="ignore", invalid="ignore"):
            n = np.sqrt(np.einsum("...i,...i->...", arr, arr))
        far = ~(np.abs(n - 1.0) <= ANSWER_SLACK)
        if np.any(far):
            arr = np.array(arr, dtype=np.float64)
            arr[far] = np.nan
        return arr


@dataclasses.dataclass(frozen=True, eq=False)
class JointLimit:
    """One governed ball joint.

    Attributes:
        joint: the joint's name.
        limiter: its limiter (a :class:`SwingCone`, a :class:`SOMLimiter`, ...).
        limb_axis: limb direction in the child body's frame (unit 3-vector).
        neutral: joint orientation at the centre of the valid set (parent frame).

    Derived: ``frame``, the joint's :class:`~jointlimit.geometry.frames.JointFrame`
    (limb axis, neutral and the limiter's axis), and :attr:`holds_twist`.
    """

    joint: str
    limiter: Limiter
    limb_axis: np.ndarray
    neutral: np.ndarray

    def __post_init__(self):
        if not isinstance(self.joint, str):  # a name, as JointLimits and the engines use it
            raise LimitsSetupTypeError(f"joint must be a joint's name; got {self.joint!r}")
        problem = limiter_problem(self.limiter)
        if problem:
            raise LimitsSetupTypeError(f"joint {self.joint!r}: {problem}")
        if isinstance(self.limiter, SOMLimiter) and not self.limiter.spec.normalize:
            raise LimitsSetupError(
                f"joint {self.joint!r}: the map's output {self.limiter.spec.label} has "
                "normalize=False, whose raw answers are not unit quaternions; a joint's "
                "orientation must be one (OutputSpec(..., normalize=True))"
            )
        try:
            frame = JointFrame(self.limb_axis, self.neutral, limiter_axis(self.limiter))
        except ValueError as exc:  # one project error (also a ValueError) naming the joint
            raise quat.GeometryError(f"joint {self.joint!r}: {exc}") from None
        #: The joint's frame (:class:`jointlimit.geometry.frames.JointFrame`).
        object.__setattr__(self, "frame", frame)
        object.__setattr__(self, "limb_axis", frame.limb_axis)
        object.__setattr__(self, "neutral", frame.neutral)
        object.__setattr__(self, "_holds_twist", holds_twist(self.limiter))
        object.__setattr__(self, "_answers", _Answers(self.limiter, self.joint))

    @property
    def holds_twist(self) -> bool:
        """True if the limiter holds twist at zero (velocity clipping removes twist rate)."""
        return self._holds_twist

    @property
    def neutral_direction(self) -> np.ndarray:
        """The limb's direction at the neutral orientation, in the parent frame."""
        return self.frame.neutral_direction

    def to_map(self, q) -> np.ndarray:
        """Joint orientations ``(..., 4)`` in the limiter's map frame."""
        return self.frame.to_map(q)

    def from_map(self, q) -> np.ndarray:
        """Map-frame orientations ``(..., 4)`` back in the joint's frame."""
        return self.frame.from_map(q)

    def swing_deg(self, q) -> np.ndarray:
        """Angle (degrees) between the limb and its neutral direction."""
        return self.frame.swing_deg(q)

    def correct(self, q) -> np.ndarray:
        """Corrected joint orientations ``(..., 4)``; valid ones come back unchanged. An
        answer of the limiter that is no unit quaternion comes back as NaN, which every
        caller refuses as a non-finite answer (:class:`_Answers`)."""
        return self.frame.correct(self._answers, q)

    def clip_velocity(self, q, omega) -> np.ndarray:
        """Angular velocity ``(..., 3)`` (child frame) without its outward swing rate (and
        twist rate, for a limiter that holds twist) at orientation ``q``."""
        return self.frame.clip_velocity(q, omega, self._holds_twist)

    # -- one joint of one simulation, in plain floats (a physics step's path) ------------
    def correct_one(self, q: tuple) -> tuple | None:
        """Corrected orientation of one unit quaternion ``q`` (4 floats), or None if the
        limiter leaves it alone. Same formulas as :meth:`correct`."""
        qm = self.frame.to_map_one(q)
        o = tuple(self._answers.correct(qm).tolist())
        if o == qm:
            return None
        if not math.isfinite(o[0]):  # no unit quaternion: refused by every caller
            return (math.nan,) * 4
        o = self.frame.from_map_one(o)
        if o[0] * q[0] + o[1] * q[1] + o[2] * q[2] + o[3] * q[3] < 0.0:
            o = (-o[0], -o[1], -o[2], -o[3])
        return o

    def clip_velocity_one(self, q: tuple, omega: tuple) -> tuple:
        """:meth:`clip_velocity` for one orientation and angular velocity, as floats."""
        return self.frame.clip_velocity_one(q, omega, self._holds_twist)


class JointLimits:
    """Limiters bound to the ball joints of one model.

    Args:
        model: the ``MjModel``.
        limits: a single limiter for every selected joint, or a mapping from joint name
            to limiter.
        joints: with a single limiter: the joint names, or ``"all"``/``None`` for every
            ball joint. A *composite joint* (2-3 hinges along one chain governed as one
            orientation, :mod:`jointlimit.runtime.composite`) is named as a tuple of
            hinge names or ``"a+b"``; ``"shoulders"`` finds the model's shoulder groups.
            With a mapping of limiters, composite joints are its tuple (or ``"a+b"``)
            keys. They come after the ball joints in :attr:`joint_names` (as ``"a+b"``)
            and in ``apply_batch``'s columns; :attr:`composites` holds them.
        limb_axis, neutral: a value for every joint or a mapping per joint name;
            defaults as the module docstring says.
        clip_velocity: remove outward velocity after a correction (default True): in
            :meth:`apply`, the outward rates of every joint corrected are removed in the
            mass matrix's metric (no kinetic energy added; :mod:`.composite`'s rule), in
            :meth:`apply_batch` (no ``MjData``) a ball joint's in its own rates.
        engine: how :meth:`apply` runs: ``"python"``, ``"numba"`` (the compiled kernels
            of :mod:`jointlimit.runtime.kernels`, for :class:`SwingCone` and :class:`SOMLimiter`
            only; compiled on the first ``apply``) or ``"auto"`` (default: numba when it
            is importable and supports every limiter, else python). The limiters'
            parameters are read once, here.

    Raises:
        ValueError: a model without ball joints, an unknown joint name, or a joint that
            is not a ball joint; the message lists the model's joints; an unknown
            engine, or ``engine="numba"`` with a limiter the kernels do not support.
        ImportError: ``engine="numba"`` without numba installed.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        limits,
        *,
        joints: Sequence[str] | str | None = None,
        limb_axis=None,
        neutral=None,
        clip_velocity: bool = True,
        engine: str = "auto",
    ):
        if engine not in ENGINES:
            raise LimitsSetupError(f"engine must be one of {ENGINES}; got {engine!r}")
        # what a copy or a pickle is rebuilt from (__reduce__)
        self._init_args = (
            model,
            limits,
            {"joints": joints, "limb_axis": limb_axis, "neutral": neutral, "engine": engine},
        )
        check_model(model)
        if not isinstance(clip_velocity, bool | np.bool_):  # bool("no") is True
            raise LimitsSetupTypeError(
                f"clip_velocity must be True or False; got {clip_velocity!r}"
            )
        balls = ball_joints(model)
        if not balls and joints in (None, "all") and not isinstance(limits, Mapping):
            raise LimitsSetupError(
                f"the model has no ball joints to limit; its joints: {_describe_joints(model)}"
                " (name 2-3 hinges as one composite joint: joints=[('a', 'b')], 'a+b', or "
                "'shoulders')"
            )
        if isinstance(limits, Mapping):
            if joints is not None:
                raise LimitsSetupError("pass joints= only with a single limiter")
            pairs = list(limits.items())
            if not pairs:
                raise LimitsSetupError(
                    "no joints selected: the mapping of joint names to limiters is empty"
                )
        else:
            if not (joints is None or isinstance(joints, str | Iterable)):
                raise LimitsSetupTypeError(
                    "joints must be joint names (a string, or a list of names and hinge "
                    f"tuples), 'all' or None; got {type(joints).__name__}"
                )
            if joints in (None, "all"):
                names = balls
            elif isinstance(joints, str):  # one joint's own name may hold commas (MJCF)
                one = joint_id(model, joints) >= 0
                names = [joints] if one else [s.strip() for s in joints.split(",")]
            else:
                names = list(joints)
            if not names:
                raise LimitsSetupError("no joints selected")
            pairs = [(name, limits) for name in names]
        from . import composite  # groups of hinges governed as one orientation

        self._composite = composite
        pairs, groups = composite.split_pairs(model, pairs)
        self.model = model
        self.joints: list[JointLimit] = []
        self._qadr, self._vadr = [], []
        for name, lim in pairs:
            j = joint_id(model, name)
            if j < 0:
                raise LimitsSetupError(
                    f"unknown joint {name!r}; the model's joints: {_describe_joints(model)}"
                )
            if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_BALL:
                have = (
                    f"ball joints: {', '.join(balls)}" if balls else "the model has no ball joint"
                )
                raise LimitsSetupError(
                    f"joint {name!r} is not a ball joint; {have} (name a group of 2 or 3 "
                    "hinges as 'a+b' or a tuple, or 'shoulders' for the model's shoulders)"
                )
            la = _per_joint(limb_axis, name)
            if la is None:
                la = _custom_numeric(model, f"jointlimit:{name}:limb_axis", 3)
            if la is None:
                la = _inferred_limb_axis(model, j)
            if la is None:
                la = limiter_axis(lim)
            nq = _per_joint(neutral, name)
            if nq is None:
                nq = _custom_numeric(model, f"jointlimit:{name}:neutral", 4)
            if nq is None:
                nq = quat.identity()
            self.joints.append(JointLimit(name, lim, la, nq))
            self._qadr.append(int(model.jnt_qposadr[j]))
            self._vadr.append(int(model.jnt_dofadr[j]))
        seen: set = set()
        for jl in self.joints:
            if jl.joint in seen:
                raise LimitsSetupError(f"joint {jl.joint!r} is named twice")
            seen.add(jl.joint)
        self.composites = composite.bind_all(model, groups, limb_axis=limb_axis, neutral=neutral)
        for label, value in (("limb_axis", limb_axis), ("neutral", neutral)):
            if isinstance(value, Mapping):
                self._check_keys(label, value)
        self._corrections = 0  # see the corrections property
        self._compiled_row = None  # (ccallback dispatcher, registry row) while attached
        # (entry, ball descriptor address, group descriptor address): the compiled call of
        # composite joints and ball joints together, once composite.apply has built it
        self._groups_call = None
        self._kernel_params = None  # (fpar, ipar, wts, nbs) when apply() runs the kernel
        # the compiled step 4 of the ball joints (an engine of no groups) where apply()
        # runs the kernel and can solve with the mass matrix: hinge_kernels.apply_balls_ptrs
        self._ball_tree = None
        self._kernels = _numba_kernels(engine, self.joints)
        if self._kernels is not None:
            self._kernel_params = self._kernels.pack(
                self.joints, self._qadr, self._vadr, clip_velocity
            )
            # per-call state of the kernels (pending writes, map-node hints)
            self._state = self._kernels.new_state(self._kernel_params[1])
            single = self._kernel_params
            if self.joints:
                from . import hinge_kernels

                if hinge_kernels.HAS_SOLVE:
                    # apply()'s kernel corrects positions only: the velocities of what it
                    # moved are projected after it, in the mass matrix (apply_batch, with
                    # no MjData, keeps the kernel's joint-local clip)
                    ipar = single[1].copy()
                    single = (single[0], ipar, *single[2:])
                    self._ball_tree = hinge_kernels.CompiledGroups(
                        [], clip_velocity, model, self._vadr
                    )
            self._single_params = single  # (kept alive: the descriptor points into it)
            self._descriptor = self._kernels.descriptor(single, *self._state, model.nq, model.nv)
            self._descriptor_addr = int(self._descriptor.ctypes.data)
            self._batch_state = None
        self.clip_velocity = bool(clip_velocity)
        # (data, qpos address, qvel address) of the last checked MjData; no data at first
        # (a sentinel, so that apply(None) is checked too)
        self._arrays = (_NO_DATA, 0, 0, 0)
        # every MjData checked so far (weakly: a dropped MjData leaves), for callers that
        # alternate between several
        self._checked: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    def __reduce__(self):
        """Copied and pickled as what it was built from (the model, the limiters, the
        options, the current ``clip_velocity``) and its count of corrections: the
        engines' buffers and hints are rebuilt, and an ``attached()`` block is not
        carried over. ``copy.deepcopy`` of an env and its limits keeps one model copy."""
        model, limits, options = self._init_args
        options = {**options, "clip_velocity": self.clip_velocity}
        return (_rebuilt_limits, (model, limits, options, self.corrections))

    @property
    def engine(self) -> str:
        """``"numba"`` or ``"python"``: what :meth:`apply` runs."""
        return "python" if self._kernel_params is None else "numba"

    @property
    def clip_velocity(self) -> bool:
        """Remove outward velocity after a correction."""
        return self._clip_velocity

    @clip_velocity.setter
    def clip_velocity(self, value: bool) -> None:
        if not isinstance(value, bool | np.bool_):  # bool("no") is True
            raise LimitsSetupTypeError(f"clip_velocity must be True or False; got {value!r}")
        self._clip_velocity = bool(value)
        if self._kernel_params is not None:
            self._kernel_params[1][1] = int(self._clip_velocity)
            if self._ball_tree is not None:  # apply()'s kernel: checks, step 4 projects
                self._single_params[1][1] = self._kernels.CLIP_CHECK if value else 0
        groups = getattr(self, "_groups_engine", None)  # composite joints' compiled engine
        for eng in (groups, self._ball_tree):
            if eng is not None:
                eng.set_clip(self._clip_velocity)

    @property
    def joint_names(self) -> list[str]:
        """The ball joints' names, then each composite joint's ``"a+b"``."""
        return [jl.joint for jl in self.joints] + [cj.name for cj in self.composites]

    def __repr__(self) -> str:
        return f"JointLimits({', '.join(self.joint_names)})"

    def _check_keys(self, label: str, value: Mapping) -> None:
        """Every key of a per-joint ``limb_axis``/``neutral`` mapping names a governed
        joint: a misspelt one would leave its joint on the default silently."""
        balls = {jl.joint for jl in self.joints}
        groups = {frozenset(cj.hinges) for cj in self.composites}
        for key in value:
            if (isinstance(key, str) and key in balls) or (
                self._composite.key_hinges(key) in groups
            ):
                continue
            raise LimitsSetupError(
                f"{label} names {key!r}, which is not a governed joint; governed: "
                f"{', '.join(self.joint_names)}"
            )

    # -- explicit mode ---------------------------------------------------------------------
    def joint_quat(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """Current orientation of a governed joint (a copy).

        Raises:
            JointLimitError: ``name`` is not a governed joint, or ``data`` is an
                ``MjData`` of another model.
        """
        names = self.joint_names
        if not isinstance(name, str) or name not in names:
            raise JointLimitError(
                f"{name!r} is not a governed joint; these limits govern {', '.join(names)}"
            )
        i = names.index(name)
        if self._arrays[0] is not data and (
            type(data) is not mujoco.MjData or self._checked.get(data) is None
        ):
            self._admit(data)  # (the one check of an MjData, once: its model's joints)
        if i >= len(self.joints):  # a composite joint: its hinges' composed orientation
            return self.composites[i - len(self.joints)].orientation(data.qpos)
        return np.array(data.qpos[self._qadr[i] : self._qadr[i] + 4])

    def apply(self, data: mujoco.MjData, *, forward: bool = False) -> int:
        """Correct every governed joint of ``data`` in place; return how many moved.

        Call it after ``mj_step``; ``forward=True`` then runs ``mj_forward`` so that
        positions, contacts and sensors describe the corrected state. ``data`` must be
        an ``MjData`` of this model (or of a model with the same joints, e.g. a copy);
        it is checked the first time it is seen, before any engine touches it.

        Raises:
            TypeError: ``data`` is not an ``MjData``.
            JointLimitError: ``data`` belongs to a model of other sizes or joints
                (nothing is read or written through these limits' addresses), or a
                joint's state is not finite (nothing is written).
        """
        if forward is not False and forward is not True and not isinstance(forward, np.bool_):
            raise LimitsSetupTypeError(f"forward must be True or False; got {forward!r}")
        checked = self._arrays  # (read once: a thread may switch it meanwhile)
        if checked[0] is not data:
            known = self._checked.get(data) if type(data) is mujoco.MjData else None
            checked = (data, *known) if known is not None else self._admit(data)
            self._arrays = checked
        call = self._groups_call
        if call is not None:  # ball joints and groups in one compiled call
            moved = call[0](call[1], call[2], checked[1], checked[2], checked[3])
            if moved < 0:
                self._composite.raise_apply_error(self, data, moved)
        elif self.composites:  # ball joints and groups, checked before anything is written
            moved = self._composite.apply(self, data, checked)
        else:
            moved = self._apply_balls(data, checked)
        self.corrections += moved
        if forward and moved:
            # the MjData's own model (a copy may differ in masses, geometry, options)
            mujoco.mj_forward(getattr(data, "model", None) or self.model, data)
        return moved

    def _admit(self, data) -> tuple:
        """The one entry of an ``MjData`` into the engines: check that it is one of this
        model's (or of a model with the same joints) with float64, contiguous, writable
        ``qpos``/``qvel`` of the model's sizes, then keep it with its arrays' addresses
        (an MjData's arrays never move) and return ``(data, qpos address, qvel
        address, MjData address)``."""
        if not isinstance(data, mujoco.MjData):
            raise LimitsSetupTypeError(f"data must be a mujoco.MjData; got {type(data).__name__}")
        m = self.model
        qpos, qvel = data.qpos, data.qvel
        other = getattr(data, "model", None)  # the MjData's own model, where exposed
        fits = (
            qpos.shape == (m.nq,)
            and qvel.shape == (m.nv,)
            and (other is None or other is m or _same_joints(other, m))
        )
        if not fits:
            theirs = (
                _sizes(other)
                if other is not None
                else f"qpos of {qpos.shape[0]}, qvel of {qvel.shape[0]}"
            )
            if other is not None and _sizes(other) == _sizes(m):
                theirs += (
                    ", its joints of other kinds, names or jointlimit:* numerics, or on "
                    "another tree of bodies"
                )
            raise JointLimitError(
                f"data is an MjData of another model ({theirs}); these limits govern a "
                f"model with {_sizes(m)}: make the MjData with mujoco.MjData(model) "
                "from the limits' model"
            )
        for name, a in (("qpos", qpos), ("qvel", qvel)):
            if a.dtype != np.float64 or not a.flags.c_contiguous or not a.flags.writeable:
                raise JointLimitError(
                    f"data.{name} is not a writable contiguous float64 array "
                    f"({a.dtype}, strides {a.strides}); it cannot be corrected in place"
                )
        # (the MjData's own address too: the composite joints' velocity rule reads its
        # mass matrix; the binding's _address costs more than a whole correction)
        addresses = (int(qpos.ctypes.data), int(qvel.ctypes.data), int(data._address))
        self._checked[data] = addresses  # (the value must not refer to data)
        return (data, *addresses)

    def _raise_kernel_error(self, data: mujoco.MjData, encoded: int) -> None:
        """The JointLimitError of a kernel's failure code (the Python engine's message)."""
        i, code = status.decode(encoded)
        qa, va = self._qadr[i], self._vadr[i]
        if code in (status.ERR_NONFINITE_Q, status.ERR_ZERO_Q):
            _checked_joint_quat(data.qpos[qa : qa + 4].tolist(), self.joints[i].joint, data.time)
        values = data.qvel[va : va + 3].tolist() if code == status.ERR_NONFINITE_W else None
        raise self._error(i, code, t=data.time, values=values)

    def _error(self, i: int, code: int, **where) -> JointLimitError:
        """:func:`status.message` for governed joint ``i`` (with its limiter for a
        failing limiter's output)."""
        if code == status.ERR_NONFINITE_OUT and where.get("values") is None:
            where["values"] = repr(self.joints[i].limiter)
        return JointLimitError(status.message(self.joints[i].joint, code, **where))

    def _apply_balls(self, data: mujoco.MjData, checked) -> int:
        """Correct the ball joints of ``data`` (``checked``: its admitted arrays) with the
        numba kernels where these limits run them, else in Python; the count moved."""
        if self._kernel_params is not None:
            if self._ball_tree is not None:
                moved = self._ball_tree.apply_balls_ptrs(
                    self._descriptor_addr, self._ball_tree.descriptor_addr, *checked[1:4]
                )
            else:
                moved = self._kernels.apply_ptrs(self._descriptor_addr, checked[1], checked[2])
            if moved < 0:
                self._raise_kernel_error(data, -moved)
            return moved
        return self._apply_python(data)

    def _kernel_moved(self) -> list[int]:
        """The ball joints the last single-``MjData`` kernel call moved."""
        state = self._state[0]
        k = self._kernels
        return [j for j in range(len(self.joints)) if state[0, j * k.SI + k.S_MOVED]]

    def _apply_python(self, data: mujoco.MjData, project: bool = True):
        """The Python engine's correction of the ball joints: positions, then (where
        ``project``) step 4 of :mod:`~jointlimit.runtime.composite` on the joints moved,
        in ``data``'s mass matrix; the count moved. ``project=False`` returns ``(count,
        the joints moved)`` and leaves the velocities to the caller's projection."""
        qpos, qvel = data.qpos, data.qvel
        # Check and correct every joint first, then write: an error leaves data untouched.
        writes = []
        for i, (jl, qa, va) in enumerate(zip(self.joints, self._qadr, self._vadr, strict=True)):
            q = _checked_joint_quat(qpos[qa : qa + 4].tolist(), jl.joint, data.time)
            out = jl.correct_one(q)
            if out is None:
                continue
            if not all(math.isfinite(v) for v in out):
                raise self._error(i, status.ERR_NONFINITE_OUT, t=data.time)
            if self.clip_velocity:
                w = qvel[va : va + 3].tolist()
                if not all(abs(v) <= status.MAX_RATE for v in w):  # (NaN fails too)
                    raise self._error(i, status.ERR_NONFINITE_W, t=data.time, values=w)
            writes.append((i, qa, out))
        for _, qa, out in writes:
            qpos[qa : qa + 4] = out
        balls = [i for i, _, _ in writes]
        if not project:
            return len(writes), balls
        if balls and self.clip_velocity:
            self._composite.project_velocities(self, qvel, [], self.model, data, balls, qpos)
        return len(writes)

    def apply_batch(self, qpos: np.ndarray, qvel: np.ndarray | None = None) -> np.ndarray:
        """Correct many simulations' states in place, vectorised over simulations.

        Args:
            qpos: ``(nsim, nq)`` float64 positions, e.g. ``mujoco.batch.Batch.bind('qpos')``.
            qvel: ``(nsim, nv)`` float64 velocities, or None to leave velocities alone.

        Both must be writable NumPy float64 arrays whose rows are contiguous (any row
        spacing, as ``Batch.bind`` gives): anything else (a list, an int or bool array,
        a read-only view) is refused rather than corrected in a private copy that the
        caller would never see.

        Returns:
            ``(nsim, njoints)`` bool: which joints were corrected.

        Raises:
            StateArrayTypeError: (a ``TypeError``) not a NumPy array, or not float64.
            StateArrayError: (a ``ValueError``) a wrong shape, a read-only array, rows
                that are not contiguous or that overlap, or ``qpos`` and ``qvel`` in one
                buffer.
            JointLimitError: a governed joint's state is not finite or is a zero
                quaternion (nothing is written).
        """
        qpos = _state_array(qpos, "qpos", None, self.model.nq)
        if qvel is not None:
            qvel = _state_array(qvel, "qvel", len(qpos), self.model.nv)
            if np.shares_memory(qpos, qvel):  # a write to one would change the other
                raise StateArrayError("qpos and qvel share memory; pass separate arrays")
        pending = self._composite.prepare_batch(self, qpos, qvel) if self.composites else None
        if self._kernel_params is not None:
            # the kernel checks every simulation before it writes anything
            moved = self._apply_batch_kernel(qpos, qvel)
            return self._composite.commit_batch(self, pending, moved, qpos, qvel)
        normalised = self._checked_batch(qpos)
        moved_all = np.zeros((len(qpos), len(self.joints)), dtype=bool)
        writes = []  # every joint is checked before anything is written
        for i, (jl, qa, va) in enumerate(zip(self.joints, self._qadr, self._vadr, strict=True)):
            qn = normalised[i]
            out = jl.correct(qn)
            moved = ~np.all(out == qn, axis=-1)
            if not moved.any():
                continue
            rows = np.flatnonzero(moved)
            self._first_bad(i, rows, out[moved], status.ERR_NONFINITE_OUT)
            w = None
            if qvel is not None and self.clip_velocity:
                w = np.asarray(qvel[moved, va : va + 3], dtype=np.float64)
                self._first_bad(i, rows, w, status.ERR_NONFINITE_W, bound=status.MAX_RATE)
                w = jl.clip_velocity(out[moved], w)
            writes.append((qa, va, moved, out[moved], w))
            moved_all[:, i] = moved
        for qa, va, moved, q, w in writes:
            if w is not None:
                qvel[moved, va : va + 3] = w
            qpos[moved, qa : qa + 4] = q
        self.corrections += int(moved_all.sum())
        return self._composite.commit_batch(self, pending, moved_all, qpos, qvel)

    def _apply_batch_kernel(self, qpos: np.ndarray, qvel: np.ndarray | None) -> np.ndarray:
        """apply_batch through the compiled kernel (one simulation after another, each
        with its own state row: pending writes and map-node hints)."""
        k = self._kernels
        ipar = self._kernel_params[1]
        nsim = len(qpos)
        if self._batch_state is None or len(self._batch_state[0]) != nsim:
            self._batch_state = k.new_state(ipar, nsim)
        state, scratch = self._batch_state
        clip = ipar[1]
        if qvel is None:  # nothing to clip: a scratch velocity array and no clipping
            qvel = np.zeros((nsim, self.model.nv))
            ipar[1] = 0
        try:
            sim, code = k.apply_batch_kernel(qpos, qvel, *self._kernel_params, state, scratch)
        finally:
            ipar[1] = clip
        if sim:
            j, c = status.decode(-code)
            if c in (status.ERR_NONFINITE_Q, status.ERR_ZERO_Q):  # every bad simulation
                self._checked_batch(qpos)
            raise self._error(j, c, sims=int(sim - 1), note="nothing was written")
        moved = state[:, k.S_MOVED :: k.SI] != 0
        self.corrections += int(moved.sum())
        return moved

    def _first_bad(
        self, i: int, rows: np.ndarray, values: np.ndarray, code: int, bound: float = np.inf
    ) -> None:
        """Raise the batch kernel's error for the first row of ``values`` with a value
        that is not finite (or beyond ``bound`` in size), whose rows belong to the
        simulations ``rows``."""
        with np.errstate(invalid="ignore"):
            bad = ~np.all(np.isfinite(values) & (np.abs(values) <= bound), axis=-1)
        if bad.any():
            raise self._error(i, code, sims=int(rows[np.argmax(bad)]), note="nothing was written")

    def _checked_batch(self, qpos: np.ndarray) -> list[np.ndarray]:
        """Every governed joint's orientations in ``qpos``, checked and normalised."""
        normalised = []
        for i, qa in enumerate(self._qadr):
            q = qpos[:, qa : qa + 4]
            with np.errstate(over="ignore", invalid="ignore"):
                n2 = np.einsum("ij,ij->i", q, q)
            finite = np.isfinite(q).all(axis=1)
            for code, bad in (
                (status.ERR_NONFINITE_Q, ~finite),
                (status.ERR_HUGE_Q, finite & ~np.isfinite(n2)),
                (status.ERR_ZERO_Q, n2 < 1e-24),
            ):
                if bad.any():
                    sims = np.flatnonzero(bad).tolist()
                    raise self._error(i, code, sims=sims, note="nothing was written")
            # _checked_joint_quat's rule, row by row (the same bits as apply and the
            # kernels): scaled only where |q|^2 is off 1 by more than 1e-12
            n2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3]
            far = np.abs(n2 - 1.0) > 1e-12
            normalised.append(np.where(far[:, None], q / np.sqrt(n2)[:, None], q))
        return normalised

    # -- callback mode ---------------------------------------------------------------------
    @contextlib.contextmanager
    def attached(self, *, compiled: bool = False) -> Iterator[JointLimits]:
        """Correct this model's joints from MuJoCo's control callback while inside.

        Args:
            compiled: install the compiled C callback of :mod:`jointlimit.runtime.ccallback`
                instead of the Python dispatcher: no Python call per step, and compiling
                models works while it is installed. Needs the numba engine and no other
                control callback installed. A state that fails a check is left alone
                and the first failure is raised when the block ends (the Python
                dispatcher raises it from ``mj_step`` at once).

        Blocks of the same limits may nest with the Python dispatcher: the limits stay
        attached until the outermost block ends.

        Which models: the Python dispatcher governs the limits' model and any other
        ``MjModel`` with the same joints at the same addresses (a ``copy.copy`` of it,
        the same file loaded again), as :meth:`apply` takes their data; a model that
        matches the joints of several attached limits is left alone and reported when
        the block ends. The compiled callback governs the limits' own ``MjModel``
        only: another one with its sizes stepped inside the block (most likely a copy)
        is left alone and reported when the block ends. In either mode the correction happens
        inside ``mj_step`` before MuJoCo integrates, so ``data.qpos`` after the step is
        the corrected state moved on by one step; call :meth:`apply` after ``mj_step``
        where that post-step state must itself be limited. The callback runs inside
        ``mj_forward`` too, after MuJoCo's position and velocity stages: an
        ``mj_forward`` inside the block leaves ``qpos`` corrected but ``xpos``,
        ``xquat``, sensors and contacts describing the pose before the correction (as
        that step's forces are); ``apply(data, forward=True)`` in place of that
        ``mj_forward`` leaves them consistent.

        MuJoCo's control callback is one for the whole process. Install your own one
        before the first block: the Python dispatcher calls it after correcting. A
        callback installed inside a block replaces the dispatcher, and unless it calls
        the one it replaced its steps go uncorrected: the block reports that when it
        ends, and a block opened meanwhile is refused. Threads may each attach and step
        their own models at once; but the first block's start and the last one's end
        install and remove MuJoCo's callback, which a thread inside ``mj_step`` at that
        moment can find half-changed (MuJoCo reads it twice per call: a crash in C, or
        the binding's "py_mjcb_control is null"), so open and close those while no other
        thread steps.

        Raises:
            ValueError: ``compiled=True`` without the numba engine.
            RuntimeError: ``compiled=True`` with another control callback installed, or a
                MuJoCo whose struct layout does not check out; another ``JointLimits``
                already attached to the same model; a nested ``compiled=True`` block of
                the same limits; the control callback replaced inside an open block.
            JointLimitError: (``compiled=True``, at the end of the block) a step's state
                failed a check; that step was left uncorrected. (Either mode, at the end
                of the block) a model like the limits' was stepped and not governed, as
                above, or the control callback was replaced inside the block.
        """
        if not compiled:
            with _ATTACH_LOCK:  # (threads attaching their own models: one at a time)
                if _compiled_installed():
                    raise AttachError(
                        "the compiled callback is installed (another attached(compiled=True) "
                        "block): nest attached(compiled=True) blocks instead"
                    )
                _DISPATCHER.add(self)

            def detach(failed: bool) -> None:
                with _ATTACH_LOCK:
                    missed = _DISPATCHER.remove(self)
                if missed and not failed:
                    raise JointLimitError(missed)

            yield from _block(self, detach)
            return
        if self._kernel_params is not None and self.composites:
            if self._composite._engine(self) is None:
                raise LimitsSetupError(
                    "attached(compiled=True) needs a compiled limiter for every composite "
                    f"joint ({', '.join(cj.name for cj in self.composites)}); use attached()"
                )
        if self._kernel_params is None:
            raise LimitsSetupError(
                "attached(compiled=True) needs the numba engine (numba installed, "
                "SwingCone/SOMLimiter limiters); this JointLimits runs the python engine"
            )
        with _ATTACH_LOCK:
            if _DISPATCHER.installed:
                raise AttachError(
                    "the Python dispatcher is installed (an attached() block is open): "
                    "use compiled=True for every block, or for none"
                )
            current = mujoco.get_mjcb_control()
            if current is not None and not _compiled_installed():  # before any probe compiles
                raise AttachError(
                    f"a control callback is already installed ({current!r}); the compiled "
                    "callback cannot chain it: use attached() without compiled=True"
                )
            from . import ccallback

            cc = ccallback.dispatcher()
            row = cc.add(self)
            self._compiled_row = (cc, row)

        def detach_compiled(failed: bool) -> None:
            self._compiled_row = None
            with _ATTACH_LOCK:
                count, code, t, others, t_other, replaced = cc.remove(row)
            self._corrections += count
            if code and not failed:
                self._raise_compiled_error(code, t)
            if replaced and not failed:
                raise JointLimitError(_replaced_note(replaced, "attached(compiled=True)"))
            if others and not failed:
                raise JointLimitError(
                    f"another MjModel with the sizes of the limits' model ({_sizes(self.model)};"
                    " a copy of it, or the same file loaded again?) was stepped "
                    f"{others} time(s) inside attached(compiled=True), first at "
                    f"t={t_other:g}, and was not corrected: the compiled callback governs "
                    "the limits' own MjModel only; step that one, build a JointLimits on "
                    "the other, or use attached() (which governs a same-layout model)"
                )

        yield from _block(self, detach_compiled)

    def _raise_compiled_error(self, encoded: int, t: float) -> None:
        if self.composites and encoded > self._composite.GROUP_ERROR:  # a composite joint's
            raise self._composite.compiled_callback_error(self, encoded, t)
        i, code = status.decode(encoded)
        if code == status.ERR_MODEL_SIZE:  # about the model, not a joint
            raise JointLimitError(
                f"the compiled callback met a {status.PROBLEMS[code]} "
                f"({_sizes(self.model)}) at t={t:g}; nothing was written"
            )
        note = "in the compiled callback; that step was left uncorrected"
        if code == status.ERR_NONFINITE_Q:  # the kernel tests |q|^2: say what that covers
            note = f"NaN, infinite or too large to normalise; {note}"
        raise self._error(i, code, t=t, note=note)

    @property
    def corrections(self) -> int:
        """Number of joint corrections made so far (by every mode)."""
        live = self._compiled_row
        return self._corrections + (live[0].counts(live[1]) if live else 0)

    @corrections.setter
    def corrections(self, value: int) -> None:
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise LimitsSetupTypeError(f"corrections must be an integer; got {value!r}")
        if value < 0:
            raise LimitsSetupError(f"corrections must be a count (>= 0); got {value}")
        self._corrections = int(value) - (
            self._compiled_row[0].counts(self._compiled_row[1]) if self._compiled_row else 0
        )


def _rebuilt_limits(model, limits, options, corrections) -> JointLimits:
    """:meth:`JointLimits.__reduce__`'s rebuild."""
    out = JointLimits(model, limits, **options)
    out.corrections = corrections
    return out


def _block(value, detach):
    """The body of an ``attached()`` block: yield ``value``, then always call
    ``detach(failed)``, ``failed`` telling whether the block raised (its checks then
    raise nothing over the block's own exception)."""
    failed = False
    try:
        yield value
    except BaseException:
        failed = True
        raise
    finally:
        detach(failed)


def _compiled_installed() -> bool:
    import sys

    cc = sys.modules.get(__package__ + ".ccallback")
    return bool(cc is not None and cc._COMPILED is not None and cc._COMPILED.installed)


ENGINES: tuple[str, ...] = ("auto", "python", "numba")


_NO_DATA = object()


def _sizes(model) -> str:
    return f"nq={model.nq}, nv={model.nv}, {model.njnt} joints"


def _same_joints(a: mujoco.MjModel, b: mujoco.MjModel) -> bool:
    """True if two models lay out the same joints at the same qpos/qvel addresses on
    the same tree of dofs (a model and its copy, or one file compiled twice): the
    velocity rule solves with one model's mass-matrix layout and the other's factor."""
    if a._address == b._address:
        return True
    return bool(
        (a.nq, a.nv, a.njnt, a.nM) == (b.nq, b.nv, b.njnt, b.nM)
        and np.array_equal(a.jnt_type, b.jnt_type)
        and np.array_equal(a.jnt_qposadr, b.jnt_qposadr)
        and np.array_equal(a.jnt_dofadr, b.jnt_dofadr)
        and np.array_equal(a.dof_parentid, b.dof_parentid)
        and _names_and_frames(a) == _names_and_frames(b)
    )


def _names_and_frames(m: mujoco.MjModel) -> tuple:
    """The joints' names and the ``jointlimit:*`` custom numerics (names and values)
    of a model: a leg laid out like an arm is not the arm, nor is the arm with another
    neutral orientation written into its file."""
    joints = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt))
    frames = []
    for i in range(m.nnumeric):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_NUMERIC, i) or ""
        if name.startswith("jointlimit:"):
            adr, size = int(m.numeric_adr[i]), int(m.numeric_size[i])
            frames.append((name, tuple(m.numeric_data[adr : adr + size].tolist())))
    return joints, tuple(frames)


def _state_array(a, name: str, nsim: int | None, n: int) -> np.ndarray:
    """The one check of a batch state array before an engine writes it in place."""
    shape = f"({'nsim' if nsim is None else nsim}, {n})"
    if not isinstance(a, np.ndarray):
        raise StateArrayTypeError(
            f"{name} must be a NumPy float64 array of shape {shape}, corrected in place; "
            f"got a {type(a).__name__} (a copy would be corrected and the caller's state "
            "left as it was)"
        )
    if type(a) is not np.ndarray:  # np.matrix, masked arrays: * and indexing differ
        raise StateArrayTypeError(
            f"{name} must be a plain NumPy array, not a {type(a).__name__}; pass "
            "np.asarray(x) (a view of the same memory) and it is corrected in place"
        )
    if a.ndim != 2 or a.shape[1] != n or (nsim is not None and a.shape[0] != nsim):
        raise StateArrayError(f"{name} must have shape {shape}; got {a.shape}")
    if a.dtype != np.float64:
        raise StateArrayTypeError(
            f"{name} must be float64; got {a.dtype} (it would hold truncated "
            "orientations): convert it with np.asarray(x, dtype=np.float64) and pass that"
        )
    if not a.flags.writeable:
        raise StateArrayError(f"{name} is read-only; the correction is made in place")
    if a.shape[0] and a.shape[1] and a.strides[1] != a.itemsize:
        raise StateArrayError(
            f"{name}'s rows must be contiguous (strides {a.strides}); pass "
            "np.ascontiguousarray(x) and copy the result back"
        )
    if a.shape[0] > 1 and abs(a.strides[0]) < n * a.itemsize:
        raise StateArrayError(f"{name}'s rows overlap in memory (strides {a.strides})")
    return a


_NUMBA_REFUSED: list[str] = []  # why numba could not load, once said


def _numba_refused(engine: str, why: str) -> None:
    """No compiled kernels, for ``why``: an error for ``engine="numba"``; for ``"auto"``
    the Python engine, with one warning a process."""
    if engine == "numba":
        raise LimitsSetupError(f"engine='numba': {why}")
    if not _NUMBA_REFUSED:  # once a process: every JointLimits would say it again
        _NUMBA_REFUSED.append(why)
        warnings.warn(f"{why}; limits run in the Python engine", RuntimeWarning, stacklevel=4)


def _numba_kernels(engine: str, joints: list[JointLimit]):
    """The :mod:`jointlimit.runtime.kernels` module if ``apply`` should use it, else None."""
    if engine == "python":
        return None
    try:
        from . import kernels
    except ImportError as exc:
        if engine == "auto":
            return None
        raise ImportError(
            f"engine='numba' needs numba (pip install numba); importing it failed: {exc}"
        ) from exc
    except ValueError as exc:  # numba refuses its NUMBA_* settings when imported
        bad = ", ".join(sorted(k for k in os.environ if k.startswith("NUMBA_"))) or "none"
        why = f"numba refused to load ({exc} NUMBA_* settings: {bad})"
        return _numba_refused(engine, why)
    if kernels.numba.config.DISABLE_JIT:  # numba's debugging switch: no compiled code
        why = "numba compiles nothing under NUMBA_DISABLE_JIT=1"
        return _numba_refused(engine, why)
    unsupported = [jl for jl in joints if not kernels.supported(jl.limiter)]
    if not unsupported:
        return kernels
    if engine == "auto":
        return None
    names = ", ".join(f"{jl.joint!r} ({type(jl.limiter).__name__})" for jl in unsupported)
    raise LimitsSetupError(
        "engine='numba' supports SwingCone and SOMLimiter limiters only (limiters whose "
        f"own class declares a kind in {kernels.KINDS} and has engine_params()); "
        f"unsupported: {names}; use engine='python' or 'auto'"
    )


def _per_joint(value, name: str):
    if value is None:
        return None
    if isinstance(value, Mapping):
        return value.get(name)
    return value


def _checked_joint_quat(q: list, joint: str, t: float) -> tuple:
    """Four floats of a joint's qpos quaternion, normalised, or a clear error."""
    w, x, y, z = q
    n2 = w * w + x * x + y * y + z * z
    if not math.isfinite(n2):
        finite = all(math.isfinite(v) for v in q)  # finite entries whose square overflows
        raise JointLimitError(
            status.message(
                joint,
                status.ERR_HUGE_Q if finite else status.ERR_NONFINITE_Q,
                values=q,
                t=t,
                note="the simulation diverged before the correction",
            )
        )
    if n2 < 1e-24:
        raise JointLimitError(status.message(joint, status.ERR_ZERO_Q, values=q, t=t))
    if abs(n2 - 1.0) <= 1e-12:
        return (w, x, y, z)
    n = math.sqrt(n2)
    return (w / n, x / n, y / n, z / n)


def attach(model: mujoco.MjModel, limiter, **kwargs) -> JointLimits:
    """Shorthand for :class:`JointLimits` (same arguments)."""
    return JointLimits(model, limiter, **kwargs)


# ------------------------------------------------------------------------- the dispatcher
class _Dispatcher:
    """The one control callback this library installs, shared by every attachment.

    It keeps the callback that was installed before it and calls it after correcting,
    and under RK4 it corrects only at the first of the four calls of a step: the other
    three come at the stage times ``t + h/2, t + h/2, t + h`` and are skipped.

    Nested ``attached()`` blocks of the same limits are counted: the limits stay
    attached until the outermost block ends.

    A model stepped that is none of the attached limits' models but lays out the same
    joints (:func:`_same_joints`: a copy, the same file compiled again) is governed by
    the limits whose model it matches; where it matches several, it is left alone and
    each of them reports it when its block ends (:meth:`remove`).
    """

    def __init__(self):
        self.limits: dict[int, JointLimits] = {}
        self.depth: dict[int, int] = {}  # open attached() blocks per model
        self.threads: dict[int, int] = {}  # the thread that opened each model's block
        self.previous = None
        self._previous_call = None  # how to call it: C callbacks take the structs' addresses
        self.installed = False
        self._chained = False  # called by a callback that replaced it (so not replaced)
        self.suspended = 0  # open compiling() blocks, which took it out for a while
        self.handback = None  # what compiling() puts back where the last block ended inside
        self._stages: dict[int, list[float]] = {}
        # id of a model that is none of the attached ones -> (weak reference to it, the
        # limits that govern it or None); cleared whenever the attachments change
        self._others: dict[int, tuple] = {}
        self._missed: dict[int, str] = {}  # model key -> why a like model went ungoverned

    def add(self, limits: JointLimits) -> None:
        """Open one block of ``limits`` (called under ``_ATTACH_LOCK``)."""
        key = id(limits.model)
        if key in self.limits and self.limits[key] is not limits:
            raise AttachError(
                "another JointLimits is already attached to this model; "
                "combine the joints into one JointLimits"
            )
        replaced = self.replaced()
        if replaced is not None:  # its steps would go uncorrected, and nobody would know
            raise AttachError(
                f"the control callback was replaced inside an open attached() block (it is "
                f"now {replaced}), so these limits would not be applied: install your own "
                "callback before the first block (the dispatcher calls it after correcting)"
            )
        if key in self.limits:
            self.depth[key] += 1  # a nested block of the same limits
            return
        if not self.installed:
            previous = mujoco.get_mjcb_control()
            self.previous = None if previous is self else previous  # (never itself)
            self._previous_call = _caller(self.previous)
            mujoco.set_mjcb_control(self)
            self.installed = True
            self._chained = False
        self.limits[key] = limits
        self.depth[key] = 1
        self.threads[key] = threading.get_ident()
        self._others = {}

    def remove(self, limits: JointLimits) -> str | None:
        """End one block of ``limits``; at the outermost, detach them and return why a
        model like theirs went ungoverned meanwhile (None if none did)."""
        key = id(limits.model)
        if self.limits.get(key) is not limits:
            return None
        self.depth[key] -= 1
        if self.depth[key] > 0:  # an outer block of the same limits is still open
            return None
        del self.limits[key], self.depth[key]
        self.threads.pop(key, None)
        missed = self._missed.pop(key, None)
        self._stages = {}
        self._others = {}
        if not self.limits:
            self._missed = {}
        replaced = self.replaced()
        if replaced is not None:
            note = _replaced_note(replaced, "attached()")
            missed = note if missed is None else f"{note}; and {missed}"
        if not self.limits and self.installed:
            if mujoco.get_mjcb_control() is self:
                mujoco.set_mjcb_control(self.previous)
            elif self.suspended:  # inside compiling(): it puts this back at its end
                self.handback = self.previous
            self.previous = self._previous_call = None  # (one installed inside stays)
            self.installed = False
        return missed

    def replaced(self) -> str | None:
        """What replaced this dispatcher as MuJoCo's control callback while installed,
        unless that callback calls this one (as seen in a step); None if nothing did."""
        if not self.installed or self._chained or self.suspended:
            return None
        current = mujoco.get_mjcb_control()
        return None if current is self else repr(current)

    def _governing(self, m) -> JointLimits | None:
        """The limits that govern model ``m``: its own, else those of the one attached
        model with the same joints (a copy), else None."""
        limits = self.limits.get(id(m))
        if limits is not None or not self.limits:
            return limits
        known = self._others.get(id(m))
        if known is not None and known[0]() is m:
            return known[1]
        like = [lim for lim in self.limits.values() if _same_joints(m, lim.model)]
        found = like[0] if len(like) == 1 else None
        if len(like) > 1:
            names = " and ".join(repr(lim) for lim in like)
            for lim in like:
                self._missed.setdefault(
                    id(lim.model),
                    f"a model stepped inside attached() lays out the same joints as the "
                    f"models of {names} and was not corrected (which limits it should take "
                    "is ambiguous): build a JointLimits on that model, or step the limits' "
                    "own models",
                )
        if not like:  # the limits' sizes but other joints: most likely a mistake, report it
            for lim in self.limits.values():
                if (m.nq, m.nv) == (lim.model.nq, lim.model.nv):
                    self._missed.setdefault(
                        id(lim.model),
                        f"a model with the sizes of the model of {lim!r} ({_sizes(m)}) but "
                        "other joints or addresses was stepped inside attached() and not "
                        "corrected: build a JointLimits on that model",
                    )
        if len(self._others) > 256:  # models made and dropped inside a long block
            self._others = {k: v for k, v in self._others.items() if v[0]() is not None}
        self._others[id(m)] = (weakref.ref(m), found)
        return found

    def __call__(self, m, d) -> None:
        with _ATTACH_LOCK:  # (the lookups write caches that add and remove clear)
            limits = self._governing(m)
            start = limits is not None and self._is_step_start(m, d)
            if not self._chained and mujoco.get_mjcb_control() is not self:
                self._chained = True  # another callback took our place and calls us
        if start:
            try:
                limits.apply(d)
            except JointLimitError:
                raise
            except Exception as exc:  # surface with the joint context, keep state sane
                raise JointLimitError(
                    f"jointlimit control callback failed at t={d.time:g}: "
                    f"{type(exc).__name__}: {exc}"
                ) from exc
        if self._previous_call is not None:
            self._previous_call(m, d)

    def _is_step_start(self, m, d) -> bool:
        if m.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4:
            return True
        key = id(d)
        pending = self._stages.get(key)
        if pending and d.time == pending[0]:
            pending.pop(0)
            return False
        h = m.opt.timestep
        self._stages[key] = [d.time + h * 0.5, d.time + h * 0.5, d.time + h * 1.0]
        return True


# (both kept through importlib.reload, which runs this module again in the same
# namespace: the blocks open before it end on the dispatcher they opened on)
_DISPATCHER: _Dispatcher = globals().get("_DISPATCHER") or _Dispatcher()
#: Held while a block opens or closes (either dispatcher), while :func:`compiling`
#: suspends the callback, and while the Python dispatcher looks up a step's limits:
#: threads attaching and stepping their own models at once must not take the same
#: registry row or record the dispatcher as its own previous callback.
_ATTACH_LOCK = globals().get("_ATTACH_LOCK") or threading.RLock()


def _caller(callback):
    """A Python function calling ``callback`` with the models and datas MuJoCo passes
    the dispatcher: a C function (a ``ctypes`` function pointer, as ``numba.cfunc(...)
    .ctypes`` is) takes their structs' addresses."""
    if callback is None or not isinstance(callback, ctypes._CFuncPtr):
        return callback
    return lambda m, d: callback(m._address, d._address)


def _replaced_note(current: str, block: str) -> str:
    return (
        f"MuJoCo's control callback was replaced inside {block} (it is now {current}): "
        "steps taken after that were not limited; install your own control callback "
        "before the block (attached() calls it after correcting)"
    )


@contextlib.contextmanager
def compiling() -> Iterator[None]:
    """Suspend the installed control callback while compiling a model.

    MuJoCo cannot compile a model (``MjModel.from_xml_*``, ``MjSpec.compile``) while a
    Python control callback is installed ("engine error: Python exception raised");
    wrap such calls in ``with jointlimit.runtime.attach.compiling():``. The compiled
    callback of ``attached(compiled=True)`` is left installed (models compile under
    it).

    MuJoCo's callback is one for the whole process: while the block suspends the
    Python dispatcher, no thread's steps are limited, so it is refused (AttachError)
    while another thread has an ``attached()`` block open; ``attached(compiled=True)``
    needs no suspending.
    A block of :meth:`JointLimits.attached` that ends inside leaves the callback the
    dispatcher would have restored, not the dispatcher.
    """
    with _ATTACH_LOCK:
        previous = mujoco.get_mjcb_control()
        suspend = previous is not None and not _compiled_installed()
        me = threading.get_ident()
        others = [lim for k, lim in _DISPATCHER.limits.items() if _DISPATCHER.threads[k] != me]
        if suspend and previous is _DISPATCHER and others:
            raise AttachError(
                f"compiling() would suspend the limits of {', '.join(map(repr, others))}, "
                "attached in another thread, for every step it takes meanwhile (MuJoCo's "
                "control callback is one for the whole process): compile before attaching, "
                "in the thread that attached, or use attached(compiled=True), under which "
                "models compile"
            )
        if suspend:
            mujoco.set_mjcb_control(None)
            _DISPATCHER.suspended += 1
    try:
        yield
    finally:
        if suspend:
            with _ATTACH_LOCK:
                _DISPATCHER.suspended -= 1
                if previous is _DISPATCHER and not _DISPATCHER.installed:
                    previous = _DISPATCHER.handback  # (its last block ended inside)
                if mujoco.get_mjcb_control() is None:
                    mujoco.set_mjcb_control(previous)


@contextlib.contextmanager
def mujoco_hook(get, put, value) -> Iterator[None]:
    """One of MuJoCo's global hooks (``get``/``put``: ``mujoco.get_mjcb_control`` and
    ``mujoco.set_mjcb_control``, say) set to ``value`` for the block, the one before put
    back after it."""
    previous = get()
    put(value)
    try:
        yield
    finally:
        put(previous)
