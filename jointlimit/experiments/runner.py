"""Run scenarios with limiters and measure them against the analytic cone.

:func:`run` simulates one (setup, scenario, seed) in explicit mode: each step applies the
scenario's torques to ``qfrc_applied``, calls ``mj_step``, then the limiter's
``apply``. It records each governed joint's orientation after the step (*pre*) and after
the correction (*post*). :func:`metrics` turns those into numbers, with the analytic
cone's swing limit (the limb direction's angle from the neutral direction) as ground
truth:

``violation_deg_max`` / ``violation_deg_mean``
    degrees beyond the cone after correction (over steps and joints);
``outside_fraction``
    fraction of steps ending more than 0.01° outside;
``correction_err_deg_mean``
    on steps that left the cone: angle between the corrected limb direction and the
    ideal one (the pre-correction direction clamped onto the rim); no correction scores
    the whole violation;
``needless_correction_rate``
    on steps that stayed inside: fraction whose limb moved more than 0.5° by correction;
``smoothness``
    mean angular acceleration of the limb direction (rad/s^2), lower is smoother;
``us_per_step``
    wall-clock microseconds of ``mj_step`` plus correction, measured after a warm-up
    (:data:`WARMUP_STEPS` steps on a scratch ``MjData``, which load the compiled
    kernels and fill the caches), over the run's own states replayed in a plain loop
    (its recorded forces from its start), so that it is the steady per-step cost that
    ``benchmarks/step.py`` measures too;
``setup_s``
    seconds of that warm-up (the one-time kernel load or compile included), reported
    apart and not part of ``us_per_step``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from ..errors import ExperimentError, SimulationFailure
from ..geometry import quaternion as quat
from .scenarios import SCENARIOS, scaled_drive
from .setups import Setup

__all__ = [
    "SimulationError",
    "Run",
    "run",
    "metrics",
    "METRICS",
    "OUTSIDE_TOL_DEG",
    "NEEDLESS_DEG",
    "WARMUP_STEPS",
]

#: Steps simulated (and corrected) on a scratch MjData before a run's timed steps.
WARMUP_STEPS = 200
OUTSIDE_TOL_DEG = 0.01
NEEDLESS_DEG = 0.5
METRICS = (
    "violation_deg_max",
    "violation_deg_mean",
    "outside_fraction",
    "correction_err_deg_mean",
    "needless_correction_rate",
    "smoothness",
    "us_per_step",
)


_DIVERGED = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


class SimulationError(SimulationFailure):
    """A run's simulation diverged."""


@dataclasses.dataclass(eq=False)
class Run:
    """Recorded states of one run.

    Attributes:
        scenario, limiter, seed: what ran.
        dt: timestep (s).
        pre, post: ``(steps, J, 4)`` joint orientations before and after correction.
        qpos: ``(steps, nq)`` the model's positions after each step (for rendering).
        seconds: wall-clock time of stepping and correcting (after the warm-up).
        setup: the setup that ran.
        setup_seconds: wall-clock time of the warm-up (kernel load included).
    """

    scenario: str
    limiter: str
    seed: int
    dt: float
    pre: np.ndarray
    post: np.ndarray
    qpos: np.ndarray
    seconds: float
    setup: Setup
    setup_seconds: float = 0.0

    def swing_deg(self, which: str = "post") -> np.ndarray:
        """``(steps, J)`` limb angle from the neutral direction, degrees."""
        q = self.pre if which == "pre" else self.post
        return np.stack(
            [jl.swing_deg(q[:, i]) for i, jl in enumerate(self.setup.geometry.joints)], axis=-1
        )

    def violation_deg(self, which: str = "post") -> np.ndarray:
        return np.maximum(self.swing_deg(which) - self.setup.cone.half_angle_deg, 0.0)

    def directions(self, which: str = "post") -> np.ndarray:
        """``(steps, J, 3)`` limb directions in the parent frames."""
        q = self.pre if which == "pre" else self.post
        limb = np.stack([jl.limb_axis for jl in self.setup.geometry.joints])
        return quat.rotate(q, np.broadcast_to(limb, q.shape[:-1] + (3,)))


def run(
    setup: Setup,
    scenario: str,
    *,
    seed: int = 0,
    steps: int = 2000,
    progress: Callable[[], None] | None = None,
) -> Run:
    """Simulate ``scenario`` with ``setup`` for ``steps`` steps (explicit correction).

    Raises:
        ValueError: unknown scenario or a non-positive step count.
        SimulationError: MuJoCo reported a diverged state (bad accelerations).
        jointlimit.runtime.attach.JointLimitError: a governed joint's state became non-finite.
    """
    factory = SCENARIOS.get_factory(scenario)
    if steps < 2:
        raise ExperimentError(f"steps must be at least 2; got {steps}")
    with _mujoco_warnings() as heard:
        return _run(setup, scenario, factory, seed, steps, progress, heard)


@contextlib.contextmanager
def _mujoco_warnings():
    """MuJoCo's warnings, kept in a list instead of printed on stderr (and written to
    ``MUJOCO_LOG.TXT``): a diverged run is reported by one :class:`SimulationError`."""
    heard: list[str] = []
    before = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(heard.append)
    try:
        yield heard
    finally:
        mujoco.set_mju_user_warning(before)


def _run(setup, scenario, factory, seed, steps, progress, heard) -> Run:
    m = setup.model
    limits = setup.limits
    setup_seconds = _warm_up(m, limits)
    heard.clear()  # (a passive warm-up that fails is the run's to report)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(seed)
    extra = {"model": m, "data": d} if getattr(factory, "needs_data", False) else {}
    drive = factory(
        setup.geometry.joints,
        half_angle_deg=setup.cone.half_angle_deg,
        steps=steps,
        dt=m.opt.timestep,
        rng=rng,
        **extra,
    )
    whole = bool(extra)  # such a drive returns generalised forces for every dof
    if not whole:  # torques scaled to each joint's own inertia and the time step
        drive = scaled_drive(drive, setup.drive_scale, m.opt.timestep)
    nj = len(setup.geometry.joints)
    pre = np.empty((steps, nj, 4))
    post = np.empty((steps, nj, 4))
    qpos = np.empty((steps, m.nq))
    forces = np.empty((steps, m.nv))  # what the drive applied, for the timed replay
    for k in range(steps):
        tau = drive(k, setup.joint_quats(d), setup.joint_vels(d))
        if whole:
            d.qfrc_applied[:] = tau
        else:
            limit = setup.drive_limit(d)  # (1 on the arm: its drives are as written)
            setup.apply_torques(d, tau if limit >= 1.0 else limit * tau)
        forces[k] = d.qfrc_applied
        reached = d.time + m.opt.timestep  # MuJoCo resets the time of a diverged state
        mujoco.mj_step(m, d)
        pre[k] = setup.joint_quats(d)
        if limits is not None:
            limits.apply(d)
        post[k] = setup.joint_quats(d) if limits is not None else pre[k]
        qpos[k] = d.qpos
        if any(d.warning[w].number for w in _DIVERGED) or not np.all(np.isfinite(d.qpos)):
            # MuJoCo resets a diverged simulation itself; measuring on would hide it.
            said = heard[0].split(". ")[0] if heard else ""  # (its time is MuJoCo's reset)
            raise SimulationError(
                f"{setup.name}/{scenario} (seed {seed}): the simulation "
                f"diverged at step {k} (t={reached:.3f} s)"
                + (f"; MuJoCo: {said}" if said else "")
                + f"; the model's timestep is {m.opt.timestep:g} s (a smaller one, or more "
                "damping or armature, may keep it stable)"
            )
        if progress is not None and k % 500 == 499:
            progress()
    seconds = _timed_replay(m, limits, forces)
    return Run(
        scenario, setup.name, seed, m.opt.timestep, pre, post, qpos, seconds, setup, setup_seconds
    )


def _timed_replay(m: mujoco.MjModel, limits, forces: np.ndarray) -> float:
    """Seconds of ``mj_step`` plus the correction over the run's own states: the run's
    recorded forces replayed from its start (the run is deterministic) in a plain loop,
    as a user's loop would step. Timing the run itself would count against each step
    the scenario's Python drive and the recording between steps (clock calls, and the
    caches they evict): 0.7-2 us a step on the arm. The limits' correction count is
    left as the run made it."""
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    before = None if limits is None else limits.corrections
    t0 = time.perf_counter()
    try:
        for f in forces:
            d.qfrc_applied[:] = f
            mujoco.mj_step(m, d)
            if limits is not None:
                limits.apply(d)
    finally:
        if limits is not None:
            limits.corrections = before
    return time.perf_counter() - t0


def _warm_up(m: mujoco.MjModel, limits) -> float:
    """Step and correct a scratch MjData (the model at rest under gravity)
    :data:`WARMUP_STEPS` times; return the seconds taken. The first call of the compiled
    kernels loads (or compiles) them whichever branch it takes. The limits' correction
    count is left as it was and the run's own MjData starts fresh, so nothing of this
    reaches the run's numbers (the kernels' map-node hints only speed up a search whose
    result does not depend on them). A warm-up state that fails a check ends the
    warm-up: the run itself reports what is wrong."""
    t0 = time.perf_counter()
    d = mujoco.MjData(m)
    before = None if limits is None else limits.corrections
    try:
        for _ in range(WARMUP_STEPS):
            mujoco.mj_step(m, d)
            if limits is not None:
                limits.apply(d)
    except SimulationFailure:
        pass
    finally:
        if limits is not None:
            limits.corrections = before
    return time.perf_counter() - t0


def metrics(r: Run) -> dict:
    """The numbers of one run (see the module docstring)."""
    h = r.setup.cone.half_angle_deg
    sw_pre, sw_post = r.swing_deg("pre"), r.swing_deg("post")
    viol = np.maximum(sw_post - h, 0.0)
    d_pre, d_post = r.directions("pre"), r.directions("post")
    outside = sw_pre > h
    # ideal: the pre-correction direction turned toward the neutral direction onto the rim
    n = np.stack([jl.neutral_direction for jl in r.setup.geometry.joints])
    ideal = _clamp_direction(d_pre, np.broadcast_to(n, d_pre.shape), np.deg2rad(h))
    err = _angle_deg(d_post, ideal)
    moved = _angle_deg(d_post, d_pre)
    w = quat.cross(d_post[:-1], d_post[1:]) / r.dt  # direction's angular velocity
    acc = np.linalg.norm(np.diff(w, axis=0), axis=-1) / r.dt
    return {
        "violation_deg_max": float(viol.max()),
        "violation_deg_mean": float(viol.mean()),
        "outside_fraction": float(np.mean(viol > OUTSIDE_TOL_DEG)),
        "correction_err_deg_mean": float(err[outside].mean()) if outside.any() else 0.0,
        "needless_correction_rate": (
            float(np.mean(moved[~outside] > NEEDLESS_DEG)) if (~outside).any() else 0.0
        ),
        "smoothness": float(acc.mean()) if acc.size else 0.0,
        "us_per_step": r.seconds / len(r.pre) * 1e6,
        "setup_s": float(r.setup_seconds),
        "steps_outside_before_correction": float(outside.mean()),
        "correction_deg_max": float(moved.max()),
        "correction_deg_mean": float(moved[moved > 0].mean()) if np.any(moved > 0) else 0.0,
        "swing_deg_max": float(sw_post.max()),
    }


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(np.linalg.norm(quat.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def _clamp_direction(d: np.ndarray, n: np.ndarray, h: float) -> np.ndarray:
    """Unit directions ``d`` rotated toward ``n`` until at most ``h`` radians from it."""
    c = np.sum(d * n, axis=-1, keepdims=True)
    perp = d - c * n
    s = np.linalg.norm(perp, axis=-1, keepdims=True)
    theta = np.arctan2(s, c)
    u = np.where(s > 1e-12, perp / np.where(s > 1e-12, s, 1.0), 0.0)
    rim = np.cos(h) * n + np.sin(h) * u
    return np.where(theta > h, rim, d)


def run_many(
    setups: Sequence[Setup],
    scenarios: Sequence[str],
    seeds: Sequence[int],
    steps: int,
    progress: Callable[[], None] | None = None,
) -> tuple[list[dict], list[Run]]:
    """Every setup on every scenario and seed: metric rows and the seed-0 runs."""
    rows, keep = [], []
    for scenario in scenarios:
        for setup in setups:
            for seed in seeds:
                r = run(setup, scenario, seed=seed, steps=steps)
                rows.append(
                    {"scenario": scenario, "limiter": setup.name, "seed": seed, **metrics(r)}
                )
                if seed == seeds[0]:
                    keep.append(r)
                if progress is not None:
                    progress()
    return rows, keep
