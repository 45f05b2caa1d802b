"""The comparison: every limiter on every scenario and seed, with tables and pictures."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

from ..errors import ExperimentError
from ..files import retire_output
from .report import (
    plot_bars,
    plot_paths,
    plot_violation,
    render_worst,
    summarise,
    text_table,
    write_tables,
)
from .runner import run_many
from .scenarios import DEFAULT_SCENARIOS
from .setups import LIMITERS, LimiterNotApplicable, arm_model_path, build_setup

__all__ = ["compare", "DEFAULT_STEPS"]

#: 4 s of simulated time at the arm's 2 ms step.
DEFAULT_STEPS = 2000


#: The files :func:`compare` writes into its folder (tables, then plots), and the
#: rendered picture besides where it renders.
OUTPUTS = (
    "runs.csv",
    "summary.csv",
    "summary.json",
    "summary.md",
    "meta.json",
    "violation_over_time.png",
    "metrics.png",
    "limb_paths.png",
)
RENDERED = "worst_poses.png"


def compare(
    out: Path,
    *,
    seeds: int = 5,
    steps: int = DEFAULT_STEPS,
    scenarios: Sequence[str] = DEFAULT_SCENARIOS,
    limiters: Sequence[str] = LIMITERS,
    model=None,
    joints="all",
    som=None,
    render: bool = True,
    skip_inapplicable: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Run the comparison and write its files into ``out``.

    ``joints`` are the governed joints of every setup (as ``build_setup`` takes them:
    ball joints, composite joints ``"a+b"``, ``"shoulders"``, ``"all"``).
    ``skip_inapplicable`` leaves out a limiter that has nothing to limit on those joints
    (``mujoco`` on composite joints), as a default list of limiters should; otherwise
    such a limiter is an error. The names left out are in the result's ``"skipped"``.

    Returns:
        ``{"summary": rows, "table": text, "seconds": s, "files": [...]}``.
    """
    if seeds < 1:
        raise ExperimentError(f"seeds must be at least 1; got {seeds}")
    for what, names in (("scenario", scenarios), ("limiter", limiters)):
        twice = sorted({n for n in names if list(names).count(n) > 1})
        if twice:  # its runs would count as more seeds of one row
            raise ExperimentError(f"{what} {', '.join(map(repr, twice))} named twice")
    model = arm_model_path() if model is None else Path(model)
    t0 = time.perf_counter()
    setups, skipped = [], []
    for name in limiters:
        try:
            setups.append(build_setup(name, model, som=som, joints=joints))
        except LimiterNotApplicable:
            if not skip_inapplicable:
                raise
            skipped.append(name)
    total = len(setups) * len(scenarios) * seeds
    done = [0]

    def tick():
        done[0] += 1
        if progress is not None:
            progress(done[0], total)

    rows, runs = run_many(setups, scenarios, list(range(seeds)), steps, progress=tick)
    summary = summarise(rows)
    out = Path(out)
    cone = setups[0].cone
    meta = {
        "model": str(model),
        "joints": setups[0].geometry.joint_names,
        "half_angle_deg": cone.half_angle_deg,
        "steps": steps,
        "dt": setups[0].model.opt.timestep,
        "seeds": seeds,
        "scenarios": list(scenarios),
        "limiters": list(limiters),
        "description": (
            f"{len(scenarios)} scenarios x {len(limiters)} limiters x {seeds} seeds, "
            f"{steps} steps each, on {Path(model).name}; ground truth: a "
            f"{cone.half_angle_deg:g}° swing cone about each joint's neutral direction. "
            "MuJoCo's own limit bounds the total rotation angle (twist included) and is soft."
        ),
    }
    write_tables(out, rows, summary, meta)
    plot_violation(runs, out / "violation_over_time.png")
    plot_bars(summary, out / "metrics.png")
    plot_paths(runs, out / "limb_paths.png", scenarios[0])
    files = list(OUTPUTS)
    if render and render_worst(runs, out / RENDERED):
        files.append(RENDERED)
    else:  # an earlier run's picture is not this run's
        retire_output(out / RENDERED)
    return {
        "summary": summary,
        "skipped": skipped,
        "table": text_table(summary),
        "seconds": time.perf_counter() - t0,
        "files": files,
    }
