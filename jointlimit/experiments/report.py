"""Tables and pictures of a comparison: CSV, JSON, Markdown and PNG files.

Every file is written atomically (a temporary file, then a rename), so an interrupted
run never leaves a half-written result.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import ExperimentError
from ..files import atomic_output, json_ready
from ..plot import pyplot, save_figure
from .runner import METRICS, Run

__all__ = [
    "summarise",
    "write_tables",
    "markdown_table",
    "plot_violation",
    "plot_bars",
    "plot_paths",
    "render_worst",
    "render_problem",
]

_TABLE_COLUMNS = [
    ("scenario", "scenario"),
    ("limiter", "limiter"),
    ("violation_deg_max", "viol° max"),
    ("violation_deg_mean", "viol° mean"),
    ("outside_fraction", "outside"),
    ("correction_err_deg_mean", "corr err°"),
    ("needless_correction_rate", "needless"),
    ("smoothness", "ang acc"),
    ("us_per_step", "µs/step"),
]


def summarise(rows: Sequence[dict]) -> list[dict]:
    """Mean (and standard deviation) over seeds of each (scenario, limiter)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["limiter"]), []).append(r)
    out = []
    for (scenario, limiter), rs in groups.items():
        row = {"scenario": scenario, "limiter": limiter, "seeds": len(rs)}
        for k in METRICS:
            v = np.array([r[k] for r in rs], dtype=np.float64)
            row[k] = float(v.mean())
            row[f"{k}_std"] = float(v.std())
        out.append(row)
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        if abs(v) < 1e-9:  # rounding-level residue of an exact limiter
            return "0"
        return f"{v:.3g}" if abs(v) < 0.01 or abs(v) >= 1000 else f"{v:.3f}".rstrip("0").rstrip(".")
    return str(v)


def markdown_table(summary: Sequence[dict]) -> str:
    head = "| " + " | ".join(t for _, t in _TABLE_COLUMNS) + " |"
    sep = "|" + "|".join("---" if i < 2 else "---:" for i in range(len(_TABLE_COLUMNS))) + "|"
    body = ["| " + " | ".join(_fmt(r[k]) for k, _ in _TABLE_COLUMNS) + " |" for r in summary]
    return "\n".join([head, sep, *body])


def text_table(summary: Sequence[dict]) -> str:
    cells = [[t for _, t in _TABLE_COLUMNS]] + [
        [_fmt(r[k]) for k, _ in _TABLE_COLUMNS] for r in summary
    ]
    widths = [max(len(c[i]) for c in cells) for i in range(len(_TABLE_COLUMNS))]
    lines = [
        "  ".join(
            c.ljust(w) if i < 2 else c.rjust(w)
            for i, (c, w) in enumerate(zip(row, widths, strict=True))
        )
        for row in cells
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _write_text(path: Path, text: str) -> None:
    with atomic_output(path, "w") as f:
        f.write(text)


def _csv(rows: Sequence[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def write_tables(out: Path, rows: Sequence[dict], summary: Sequence[dict], meta: dict) -> None:
    """``runs.csv`` (every seed), ``summary.csv``, ``summary.json``, ``summary.md``."""
    _write_text(out / "runs.csv", _csv(rows))
    _write_text(out / "summary.csv", _csv(summary))
    _write_text(
        out / "summary.json",
        json.dumps(json_ready(list(summary)), indent=2, allow_nan=False) + "\n",
    )
    _write_text(out / "meta.json", json.dumps(json_ready(meta), indent=2) + "\n")
    _write_text(
        out / "summary.md",
        f"# Comparison\n\n{meta.get('description', '')}\n\n{markdown_table(summary)}\n",
    )


# -------------------------------------------------------------------------------- plots
def _save(fig, path: Path) -> None:
    save_figure(fig, path, dpi=100)


def plot_violation(runs: Sequence[Run], path: Path) -> None:
    """Degrees beyond the cone over time, one panel per scenario, a line per limiter."""
    plt = pyplot()
    scenarios = list(dict.fromkeys(r.scenario for r in runs))
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(10, 2.6 * len(scenarios)), squeeze=False)
    for ax, sc in zip(axes[:, 0], scenarios, strict=True):
        for r in (r for r in runs if r.scenario == sc):
            t = np.arange(len(r.post)) * r.dt
            ax.plot(t, r.violation_deg("post").max(axis=-1), label=r.limiter, lw=1)
        ax.set_yscale("symlog", linthresh=0.1)
        ax.set_title(sc, fontsize=10)
        ax.set_ylabel("beyond cone (°)")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    axes[0, 0].legend(ncol=4, fontsize=8, loc="upper right")
    fig.suptitle("violation after each step's correction (seed 0)")
    fig.tight_layout()
    _save(fig, path)


def plot_bars(summary: Sequence[dict], path: Path) -> None:
    """One panel per metric: a bar per limiter and scenario (mean over seeds)."""
    plt = pyplot()
    scenarios = list(dict.fromkeys(r["scenario"] for r in summary))
    limiters = list(dict.fromkeys(r["limiter"] for r in summary))
    fig, axes = plt.subplots(2, 4, figsize=(15, 7))
    width = 0.8 / len(scenarios)
    x = np.arange(len(limiters))
    for ax, key in zip(axes.flat, METRICS, strict=False):
        for i, sc in enumerate(scenarios):
            vals = [
                next(r[key] for r in summary if r["scenario"] == sc and r["limiter"] == lim)
                for lim in limiters
            ]
            ax.bar(x + (i - (len(scenarios) - 1) / 2) * width, vals, width, label=sc)
        ax.set_title(key, fontsize=10)
        ax.set_xticks(x, limiters, rotation=45, ha="right", fontsize=8)
        logged = ("violation_deg_max", "us_per_step", "smoothness", "correction_err_deg_mean")
        if key in logged and any(r[key] > 0 for r in summary):  # a log axis needs a value
            ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y")
    axes.flat[-1].axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    axes.flat[-1].legend(handles, labels, loc="center")
    fig.suptitle("comparison metrics, mean over seeds")
    fig.tight_layout()
    _save(fig, path)


def plot_paths(runs: Sequence[Run], path: Path, scenario: str) -> None:
    """The first joint's limb path around its neutral direction, one panel per limiter.

    Azimuthal-equidistant view: distance from the centre is the swing angle (degrees).
    """
    plt = pyplot()
    sel = [r for r in runs if r.scenario == scenario]
    if not sel:
        raise ExperimentError(f"no runs of scenario {scenario!r}")
    cols = min(4, len(sel))
    rows = -(-len(sel) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.6 * rows), squeeze=False)
    from ..geometry.cone import orthonormal_basis

    for ax, r in zip(axes.flat, sel, strict=False):
        jl = r.setup.geometry.joints[0]
        n = jl.neutral_direction
        e1, e2 = orthonormal_basis(n)
        d = r.directions("post")[:, 0]
        theta = np.degrees(np.arctan2(np.linalg.norm(np.cross(d, n), axis=-1), d @ n))
        az = np.arctan2(d @ e2, d @ e1)
        ax.plot(theta * np.cos(az), theta * np.sin(az), lw=0.6, color="navy")
        h = r.setup.cone.half_angle_deg
        phi = np.linspace(0, 2 * np.pi, 200)
        ax.plot(h * np.cos(phi), h * np.sin(phi), color="crimson", lw=1.5)
        lim = max(h * 1.6, float(np.abs(theta).max()) * 1.05)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_title(r.limiter, fontsize=10)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(sel) :]:
        ax.axis("off")
    fig.suptitle(f"limb direction path, {scenario} (seed 0); red: the cone's rim")
    fig.tight_layout()
    _save(fig, path)


@contextlib.contextmanager
def _quiet_gl():
    """GLFW's complaints (no display, not initialised) become no output: whether
    rendering works is what :func:`render_worst` and :func:`render_problem` return."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def render_problem() -> str | None:
    """Why MuJoCo cannot render offscreen here (one line), or None where it can.

    Renders one frame of a one-geom model (a GL context is made and freed); the command
    line asks before simulating, so that a run is not wasted on a picture that cannot be
    made.
    """
    import mujoco

    with _quiet_gl():
        try:
            m = mujoco.MjModel.from_xml_string(
                "<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>"
            )
            d = mujoco.MjData(m)
            mujoco.mj_forward(m, d)
            with mujoco.Renderer(m, 8, 8) as renderer:
                renderer.update_scene(d)
                renderer.render()
        except Exception as exc:  # noqa: BLE001 - any GL failure means no rendering
            gl = os.environ.get("MUJOCO_GL") or "glfw"
            msg = " ".join(str(exc).split()) or type(exc).__name__
            return f"MuJoCo cannot render with MUJOCO_GL={gl} ({msg[:200]})"
    return None


def render_worst(runs: Sequence[Run], path: Path, *, width: int = 360, height: int = 300) -> bool:
    """Render each limiter's worst pose (largest swing after correction) of its runs.

    One renderer per model serves every limiter on it, and each is closed before this
    returns. Returns False (writing nothing) where MuJoCo cannot render (no GL context):
    set ``MUJOCO_GL=egl`` on a machine without a display.
    """
    import mujoco

    plt = pyplot()
    limiters = list(dict.fromkeys(r.limiter for r in runs))
    frames = []
    renderers: dict[int, object] = {}
    try:
        with _quiet_gl():
            for lim in limiters:
                rs = [r for r in runs if r.limiter == lim]
                best = max(rs, key=lambda r: r.swing_deg("post").max())
                k = int(np.argmax(best.swing_deg("post").max(axis=-1)))
                m = best.setup.model
                d = mujoco.MjData(m)
                d.qpos[:] = best.qpos[k]
                mujoco.mj_forward(m, d)
                renderer = renderers.get(id(m))
                if renderer is None:
                    # a model's <visual><global offwidth/offheight> may be smaller than
                    # the picture, which MuJoCo then refuses: the buffer grows to it
                    g = m.vis.global_
                    g.offwidth, g.offheight = max(g.offwidth, width), max(g.offheight, height)
                    renderer = renderers[id(m)] = mujoco.Renderer(m, height, width)
                opt = mujoco.MjvOption()
                opt.geomgroup[2] = 1  # the cone marker
                cam = (
                    "front"
                    if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "front") >= 0
                    else -1
                )
                renderer.update_scene(d, camera=cam, scene_option=opt)
                frames.append(
                    (
                        lim,
                        best.scenario,
                        float(best.violation_deg("post")[k].max()),
                        renderer.render().copy(),
                    )
                )
    except Exception:  # noqa: BLE001 - no usable GL context on this machine
        return False
    finally:
        with _quiet_gl():
            for renderer in renderers.values():
                with contextlib.suppress(Exception):
                    renderer.close()
    cols = min(4, len(frames))
    rows = -(-len(frames) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.0 * rows), squeeze=False)
    for ax, (lim, sc, v, img) in zip(axes.flat, frames, strict=False):
        ax.imshow(img)
        ax.set_title(f"{lim}\n{sc}: {v:.2f}° beyond", fontsize=9)
        ax.axis("off")
    for ax in list(axes.flat)[len(frames) :]:
        ax.axis("off")
    fig.suptitle("worst pose of each limiter (red cone: the shoulder's valid swings)")
    fig.tight_layout()
    _save(fig, path)
    return True
