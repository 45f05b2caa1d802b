"""Joint limits for gymnasium's MuJoCo environments.

:class:`JointLimitWrapper` wraps any MuJoCo gymnasium env (one whose ``env.unwrapped``
has ``model`` and ``data``: every ``gymnasium.envs.mujoco`` env and most third-party
ones) and corrects the governed joints in the env's own ``MjData`` after every
``step`` (and ``reset``), then runs ``mj_forward`` (after a step also
``mj_rnePostConstraint``, as the env does after ``mj_step``: the body forces that
Humanoid observes) and recomputes the observation, so what the agent sees is the
corrected state::

    import gymnasium as gym
    from jointlimit import SwingCone
    from jointlimit.gym import JointLimitWrapper

    env = JointLimitWrapper(gym.make("Humanoid-v5"), SwingCone(45.0, twist="free"),
                            joints="shoulders")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    info["jointlimit"]  # {"corrections": 1, "violation_deg": 3.2, ...}

``info["jointlimit"]`` holds ``corrections`` (joints corrected by this step),
``violation_deg`` (the largest violation the step produced: how far the correction
turned a joint back, :func:`correction_angles`; 0 when nothing was corrected) and
``violations_deg`` (per governed joint, in ``limits.joint_names`` order).
:func:`violations` measures any state against the limiters (slower: NumPy). The
reward is the env's own, computed before the correction. Vector envs: wrap each env, e.g.
``gymnasium.vector.SyncVectorEnv([lambda: JointLimitWrapper(gym.make(...), cone)] * 4)``
(the infos of the envs are stacked as usual).

The observation is recomputed with the env's ``_get_obs()`` (gymnasium's MuJoCo envs
have it) and passed through the observation wrappers *between* this wrapper and the env;
an env without ``_get_obs`` keeps the observation it returned, and
``info["jointlimit"]["observation_stale"]`` says so on a corrected step. Those wrappers
run twice on a corrected step, so they must be functions of the observation alone;
gymnasium's two that keep state in ``observation()`` (``NormalizeObservation``'s running
statistics, ``DelayObservation``'s queue) are refused there: wrap them outside this
wrapper, ``NormalizeObservation(JointLimitWrapper(env, limiter))``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping

import mujoco
import numpy as np

from .errors import Error
from .geometry import hinges
from .geometry import quaternion as quat
from .geometry.arrays import real_array
from .runtime.attach import JointLimits

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - gymnasium is an optional dependency
    raise ImportError(
        f"jointlimit.gym needs gymnasium (pip install 'gymnasium[mujoco]'): {exc}"
    ) from exc

__all__ = ["JointLimitWrapper", "WrapperError", "StateError", "correction_angles", "violations"]


class WrapperError(Error, TypeError):
    """The env is not a MuJoCo env this wrapper can reach."""


class StateError(Error, ValueError):
    """A ``qpos`` handed to :func:`violations` or :func:`correction_angles` that is not
    one of the limits' model: another length, or a governed joint's entries not finite."""


class _Default(str):
    """The default ``joints`` ("shoulders"), told apart from the same string given."""


_SHOULDERS = _Default("shoulders")


def _mujoco_parts(env) -> tuple[mujoco.MjModel, mujoco.MjData]:
    inner = getattr(env, "unwrapped", env)
    model, data = getattr(inner, "model", None), getattr(inner, "data", None)
    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        raise WrapperError(
            f"{type(inner).__name__} is not a MuJoCo env: env.unwrapped must have an "
            f"MjModel 'model' and an MjData 'data' (got {type(model).__name__}, "
            f"{type(data).__name__})"
        )
    return model, data


class JointLimitWrapper(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Apply joint limits to a MuJoCo gymnasium env after every step.

    The wrapper records its arguments in ``env.spec`` (gymnasium's
    ``RecordConstructorArgs``), so ``gym.make(env.spec)`` builds the same wrapped env.

    Args:
        env: the env (any wrappers around a MuJoCo env).
        limiter: one limiter for every governed joint, or a mapping name -> limiter (as
            :class:`~jointlimit.runtime.attach.JointLimits` takes).
        joints: the governed joints: ball joint names, composite joints (``("a", "b")``
            or ``"a+b"``), ``"shoulders"`` (default) or ``"all"`` (every ball joint);
            None with a mapping.
        engine, limb_axis, neutral, clip_velocity: as for ``JointLimits``.

    Attributes:
        limits: the :class:`JointLimits` on the env's model.

    Raises:
        WrapperError: the env has no MuJoCo model and data.
        ValueError: the joints do not fit the model (JointLimits' errors).
    """

    def __init__(
        self,
        env,
        limiter,
        *,
        joints=_SHOULDERS,
        engine: str = "auto",
        limb_axis=None,
        neutral=None,
        clip_velocity: bool = True,
    ):
        if isinstance(env, gymnasium.vector.VectorEnv):
            raise WrapperError(
                f"env is a vector env ({type(env).__name__}): wrap each of its envs, e.g. "
                "gymnasium.vector.SyncVectorEnv([lambda: JointLimitWrapper(gym.make(...), "
                "limiter)] * n)"
            )
        if not isinstance(env, gymnasium.Env):
            raise WrapperError(f"env must be a gymnasium.Env; got {type(env).__name__}")
        gymnasium.utils.RecordConstructorArgs.__init__(
            self,
            _disable_deepcopy=True,  # kept as given: a map limiter is large, and any
            # mapping of limiters may be passed (a MappingProxyType does not deep-copy)
            limiter=limiter,
            joints=joints,
            engine=engine,
            limb_axis=limb_axis,
            neutral=neutral,
            clip_velocity=clip_velocity,
        )
        gymnasium.Wrapper.__init__(self, env)
        # what a copy or a pickle is rebuilt from (__reduce__)
        self._options = (
            limiter,
            {
                "joints": joints,
                "engine": engine,
                "limb_axis": limb_axis,
                "neutral": neutral,
                "clip_velocity": clip_velocity,
            },
        )
        model, _ = _mujoco_parts(env)
        self.limits = JointLimits(
            model,
            limiter,
            # with a mapping, joints given (not the default) are refused by JointLimits
            joints=None if isinstance(limiter, Mapping) and joints is _SHOULDERS else joints,
            limb_axis=limb_axis,
            neutral=neutral,
            clip_velocity=clip_velocity,
            engine=engine,
        )
        self._observers = _observation_wrappers(env)
        other = _opaque_observer(env)
        if other is not None:
            name = type(other).__name__
            spaces = (other.env.observation_space, other.observation_space)
            change = "" if isinstance(other, _OBSERVING_STEPS) else f" ({spaces[0]} to {spaces[1]})"
            raise WrapperError(
                f"{name} lies between this wrapper and the env and changes the observation"
                f"{change} outside an "
                "ObservationWrapper's observation(), so a corrected step's observation "
                f"cannot be rebuilt through it; wrap it outside: {name}(JointLimitWrapper("
                "env, limiter))"
            )
        for w in self._observers:
            if isinstance(w, _STATEFUL):
                name = type(w).__name__
                raise WrapperError(
                    f"{name} lies between this wrapper and the env: its observation() "
                    "keeps state, and a corrected step re-runs it on the corrected state "
                    f"(counting the step twice); wrap it outside: {name}(JointLimitWrapper("
                    "env, limiter))"
                )
        self._get_obs = getattr(env.unwrapped, "_get_obs", None)

    def __reduce__(self):
        """Copied and pickled as it was built: the copy wraps the copy of ``env`` (a
        MuJoCo env copies as a new env from its constructor's arguments, gymnasium's
        ``EzPickle``), with limits on that env's own model."""
        limiter, options = self._options
        return (_rebuilt_wrapper, (self.env, limiter, options))

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        obs, report = self._limit(obs, stepped=True)
        info = dict(info)
        info["jointlimit"] = report
        return obs, reward, terminated, truncated, info

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        obs, report = self._limit(obs)
        info = dict(info)
        info["jointlimit"] = report
        return obs, info

    def _limit(self, obs, stepped: bool = False):
        model, data = _mujoco_parts(self.env)
        before = data.qpos.copy()
        moved = self.limits.apply(data, forward=True)
        if moved and stepped:
            # gymnasium's MuJoCo envs compute cacc, cfrc_int and cfrc_ext (Humanoid's
            # contact forces in its observation) after mj_step; mj_forward does not
            mujoco.mj_rnePostConstraint(model, data)
        nj = len(self.limits.joint_names)
        report = {"corrections": int(moved), "violation_deg": 0.0}
        if not moved:
            report["violations_deg"] = np.zeros(nj)
            return obs, report
        v = correction_angles(self.limits, before, data.qpos)
        report["violation_deg"] = float(v.max())
        report["violations_deg"] = v
        if self._get_obs is None:
            report["observation_stale"] = True
            return obs, report
        obs = self._get_obs()
        for w in self._observers:
            obs = w.observation(obs)
        return obs, report


#: Gymnasium's observation wrappers whose ``observation()`` changes their own state.
_STATEFUL = (gymnasium.wrappers.NormalizeObservation, gymnasium.wrappers.DelayObservation)
#: Wrappers whose step builds the observation from several of the env's steps while
#: keeping its space (the maximum of the last two frames), which no space test catches.
_OBSERVING_STEPS = tuple(
    w for w in (getattr(gymnasium.wrappers, "MaxAndSkipObservation", None),) if w is not None
)


def _opaque_observer(env):
    """The first wrapper between ``env`` and its innermost env that is not an
    ``ObservationWrapper`` yet gives another observation space than the env it wraps
    (``FrameStackObservation``: its stack would be dropped from a corrected step's
    observation), or None."""
    while isinstance(env, gymnasium.Wrapper):
        if isinstance(env, _OBSERVING_STEPS):  # (the same space, another observation)
            return env
        if not isinstance(env, gymnasium.ObservationWrapper):
            with contextlib.suppress(Exception):  # a space that cannot be compared
                if env.observation_space != env.env.observation_space:
                    return env
        env = env.env
    return None


def _observation_wrappers(env) -> list:
    """The observation wrappers between ``env`` and its innermost env, innermost first."""
    found = []
    while isinstance(env, gymnasium.Wrapper):
        if isinstance(env, gymnasium.ObservationWrapper):
            found.append(env)
        env = env.env
    return found[::-1]


def correction_angles(limits: JointLimits, before, after) -> np.ndarray:
    """Degrees ``(J,)`` each governed joint turned between ``qpos`` ``before`` and
    ``after`` a correction (``limits.joint_names`` order): how far outside the step had
    taken it (exactly its violation for the cone, whose correction is the nearest valid
    orientation; for a composite joint, the nearest valid one its hinges reach).

    Raises:
        StateError: ``before`` or ``after`` is not a ``qpos`` of the limits' model, or a
            governed joint's entries in it are not finite.
    """
    before, after = _qpos(limits, before, "before"), _qpos(limits, after, "after")
    pairs = [(_unit(before[qa : qa + 4]), _unit(after[qa : qa + 4])) for qa in limits._qadr]
    for cj in limits.composites:
        c = cj.chain
        qa = hinges._compose(c._nax, c.size, c._d, before[cj.qadr] - cj.ref)
        qb = hinges._compose(c._nax, c.size, c._d, after[cj.qadr] - cj.ref)
        pairs.append((np.array(qa), np.array(qb)))
    if not pairs:
        return np.zeros(0)
    a, b = (np.stack(side) for side in zip(*pairs, strict=True))
    # (2 atan2(|a* b|_vec, |a . b|): exactly 0 for an unmoved joint, where the 2 acos of
    # the dot product made 1e-6 degrees of its rounding)
    return np.degrees(quat.geodesic_angle(a, b))


def violations(limits: JointLimits, qpos) -> np.ndarray:
    """Degrees ``(J,)`` by which each governed joint of ``limits`` is outside its
    limiter at ``qpos (nq,)`` (``limits.joint_names`` order).

    Raises:
        StateError: ``qpos`` is not a ``qpos`` of the limits' model, or a governed joint's
            entries in it are not finite (a diverged state is no orientation).
    """
    qpos = _qpos(limits, qpos, "qpos")
    out = []
    for jl, qa in zip(limits.joints, limits._qadr, strict=True):
        q = _unit(qpos[qa : qa + 4])
        out.append(float(jl.limiter.violation(jl.to_map(q))))
    for cj in limits.composites:
        out.append(float(cj.violation(qpos)))
    return np.array(out)


def _qpos(limits: JointLimits, a, name: str) -> np.ndarray:
    """``a`` as a float ``(nq,)`` array whose governed entries are finite."""
    if not isinstance(limits, JointLimits):
        raise WrapperError(
            f"limits must be a jointlimit JointLimits (a wrapper's .limits); got "
            f"{type(limits).__name__}"
        )
    nq = limits.model.nq
    q = real_array(a, name, StateError, what=f"an array of {nq} numbers (the model's nq)")
    if q.shape != (nq,):
        raise StateError(f"{name} must have shape ({nq},) (the model's nq); got {q.shape}")
    idx = [qa + k for qa in limits._qadr for k in range(4)]
    idx += [int(i) for cj in limits.composites for i in np.atleast_1d(cj.qadr)]
    bad = [i for i in idx if not math.isfinite(q[i])]
    if bad:
        raise StateError(
            f"{name} is not finite at qpos[{bad[0]}], a governed joint's (a diverged state)"
        )
    return q


def _unit(q: np.ndarray) -> np.ndarray:
    """A ball joint's ``qpos`` as a unit quaternion; a zero one is the identity (as
    MuJoCo reads it)."""
    m = float(np.max(np.abs(q)))
    if m == 0.0:
        return quat.identity()
    q = q / m  # (a huge one's squared length would overflow)
    return q / math.sqrt(float(q @ q))


def _rebuilt_wrapper(env, limiter, options) -> JointLimitWrapper:
    """:meth:`JointLimitWrapper.__reduce__`'s rebuild."""
    return JointLimitWrapper(env, limiter, **options)
