"""Pictures of a map: its nodes as limb directions over the cone, and corrections.

Two panels: the unit sphere of limb directions seen obliquely, and an azimuthal
equidistant view around the cone's axis (distance from the centre is the swing angle in
degrees, so the cone is a circle of radius ``half_angle_deg``). Grid lines join
neighbouring nodes; arrows go from test inputs to the limiter's corrections.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import Error
from .files import atomic_output, shown_name
from .geometry import quaternion as quat
from .geometry.cone import SwingCone, orthonormal_basis
from .som.limiter import Limiter
from .som.network import SOM

__all__ = [
    "PlotError",
    "plot_map",
    "literal_text",
    "azimuthal",
    "plot_pose_report",
    "plot_pose_violation",
    "plot_pose_directions",
    "save_figure",
    "pyplot",
    "FIGURE_FORMATS",
]


def azimuthal(cone: SwingCone, q) -> np.ndarray:
    """``(..., 2)`` azimuthal-equidistant coordinates (degrees) of the limb direction."""
    theta, az = cone.polar(q)
    r = np.rad2deg(theta)
    return np.stack([r * np.cos(az), r * np.sin(az)], axis=-1)


#: Formats a figure is written in, by the target's suffix.
FIGURE_FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg"}


def literal_text(text: str) -> str:
    """``text`` (a file's or a joint's name in a title) as matplotlib draws it literally:
    ``$`` escaped (not mathtext), and bytes of a file name that are not UTF-8 shown as
    ``\\xff`` (a name Python read with escapes, which matplotlib cannot draw)."""
    return shown_name(str(text)).replace("$", r"\$")


def save_figure(fig, path, *, dpi=None) -> None:
    """Write ``fig`` to ``path`` atomically in the format its suffix names (PNG, PDF or
    SVG; any other suffix is refused), and close it."""
    from pathlib import Path

    try:
        fmt = FIGURE_FORMATS.get(Path(path).suffix.lower())
        with atomic_output(path, suffixes=tuple(FIGURE_FORMATS)) as f:
            fig.savefig(f, format=fmt, **({} if dpi is None else {"dpi": dpi}))
    finally:
        pyplot().close(fig)


class PlotError(Error, ValueError):
    """matplotlib cannot be loaded as the environment asks (``MPLBACKEND``)."""


def pyplot():
    """matplotlib's ``pyplot``, on the Agg backend unless one was chosen already (loaded
    on first use: the library imports no matplotlib otherwise).

    Raises:
        PlotError: matplotlib refuses the backend ``MPLBACKEND`` names (it fails on
            import, before any backend can be chosen here)."""
    try:
        import matplotlib
    except ValueError as exc:
        backend = os.environ.get("MPLBACKEND")
        if backend is None:
            raise
        raise PlotError(
            f"MPLBACKEND={backend!r}: matplotlib refuses it ({' '.join(str(exc).split())[:200]}); "
            "unset it or name a backend such as Agg"
        ) from None
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_map(
    som: SOM,
    path,
    *,
    cone: SwingCone,
    limiter: Limiter | None = None,
    inputs=None,
    title: str | None = None,
) -> None:
    """Draw ``som`` over ``cone`` into ``path`` (PNG, PDF or SVG, by its suffix).

    Args:
        som: the map.
        path: output picture (written atomically, see :func:`save_figure`).
        cone: the cone to draw and to measure directions against.
        limiter: draws an arrow from each of ``inputs`` to ``limiter.correct(input)``.
        inputs: ``(M, 4)`` unit quaternions for the arrows.
        title: figure title, drawn as written (no mathtext).
    """
    plt = pyplot()
    w = quat.normalize(som.weights)
    grid_xy = azimuthal(cone, w).reshape(som.rows, som.cols, 2)
    dirs = cone.direction(w).reshape(som.rows, som.cols, 3)

    fig = plt.figure(figsize=(11, 5.2), dpi=100)
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)

    # Sphere panel: a faint wireframe, the cone's rim, nodes and grid lines.
    u, v = np.mgrid[0 : 2 * np.pi : 25j, 0 : np.pi : 13j]
    ax3.plot_wireframe(
        np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v), color="0.85", linewidth=0.4
    )
    a = cone.axis_array
    e1, e2 = orthonormal_basis(a)
    phi = np.linspace(0, 2 * np.pi, 181)
    h = cone.half_angle
    rim = np.cos(h) * a + np.sin(h) * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    ax3.plot(*rim.T, color="crimson", linewidth=2, label=f"cone {cone.half_angle_deg:g}°")
    for line in list(dirs) + list(dirs.transpose(1, 0, 2)):
        ax3.plot(*line.T, color="steelblue", linewidth=0.6)
    ax3.scatter(*dirs.reshape(-1, 3).T, s=4, color="navy")
    ax3.quiver(0, 0, 0, *a, color="k", linewidth=1.5)
    ax3.set_box_aspect((1, 1, 1))
    ax3.set_title("limb directions of the nodes")
    ax3.legend(loc="upper left", fontsize=8)
    ax3.set_axis_off()

    # Azimuthal panel.
    for line in list(grid_xy) + list(grid_xy.transpose(1, 0, 2)):
        ax2.plot(*line.T, color="steelblue", linewidth=0.4)
    ax2.scatter(*grid_xy.reshape(-1, 2).T, s=5, color="navy", zorder=3, label="nodes")
    r = cone.half_angle_deg
    ax2.plot(r * np.cos(phi), r * np.sin(phi), color="crimson", linewidth=2, label="cone")
    if limiter is not None and inputs is not None:
        x = quat.as_unit(inputs, name="inputs")
        start = azimuthal(cone, x)
        end = azimuthal(cone, limiter.correct(x))
        ax2.scatter(*start.T, s=12, color="darkorange", zorder=4, label="inputs")
        for p0, p1 in zip(start, end, strict=True):
            ax2.annotate(
                "", xy=p1, xytext=p0, arrowprops=dict(arrowstyle="->", color="darkorange", lw=1)
            )
    lim = max(r * 1.9, np.abs(grid_xy).max() * 1.1)
    if limiter is not None and inputs is not None:
        lim = max(lim, np.abs(start).max() * 1.05)
    ax2.set_xlim(-lim, lim)
    ax2.set_ylim(-lim, lim)
    ax2.set_aspect("equal")
    ax2.set_xlabel("swing (degrees) along e1")
    ax2.set_ylabel("swing (degrees) along e2")
    ax2.set_title("azimuthal view: distance from centre = swing angle")
    ax2.legend(loc="upper right", fontsize=8)
    ax2.grid(alpha=0.3)
    fig.suptitle(
        literal_text(title)
        if title
        else f"{som.rows}x{som.cols} map over a {cone.half_angle_deg:g}° swing cone"
    )
    fig.tight_layout()
    save_figure(fig, path)


def _azimuthal_about(directions: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``(..., 2)`` azimuthal-equidistant coordinates (degrees) of unit ``directions``
    about the unit ``centre`` direction."""
    e1, e2 = orthonormal_basis(centre)
    along = directions @ centre
    across = np.linalg.norm(np.cross(directions, centre), axis=-1)
    r = np.degrees(np.arctan2(across, along))
    az = np.arctan2(directions @ e2, directions @ e1)
    return np.stack([r * np.cos(az), r * np.sin(az)], axis=-1)


def _hull(xy: np.ndarray) -> np.ndarray:
    """Closed convex hull (Andrew's monotone chain) of 2-D points."""
    pts = sorted(map(tuple, np.asarray(xy, dtype=float)))
    if len(pts) < 3:
        return np.array(pts + pts[:1])

    def half(points):
        out = []
        for p in points:
            while (
                len(out) >= 2
                and (
                    (out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                    - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])
                )
                <= 0
            ):
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    ring = lower[:-1] + upper[:-1]
    return np.array(ring + ring[:1])


def plot_pose_report(report, poses, out, *, limiter, limb_axis=None, neutral=None) -> None:
    """``violation.png`` (over time) and ``directions.png`` (limb directions, valid or
    not, with the boundary) for a :class:`~jointlimit.poses.assess.PoseReport`."""
    from pathlib import Path

    out = Path(out)
    plot_pose_violation(report, out / "violation.png")
    plot_pose_directions(
        report, poses, out / "directions.png", limiter=limiter, limb_axis=limb_axis, neutral=neutral
    )


def plot_pose_violation(report, path) -> None:
    """Violation over time of a :class:`~jointlimit.poses.assess.PoseReport`, as a PNG."""
    plt = pyplot()
    t = report.times if report.times is not None else np.arange(len(report.valid))
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(t, report.violation_deg, lw=1, color="crimson")
    ax.fill_between(
        t,
        0,
        report.violation_deg.max() or 1.0,
        where=~report.valid,
        color="crimson",
        alpha=0.1,
        step="mid",
        label="invalid",
    )
    ax.set_xlabel("time (s)" if report.times is not None else "frame")
    ax.set_ylabel("violation (°)")
    ax.set_title(
        f"{report.summary['invalid_fraction']:.1%} of {report.summary['n_poses']} "
        f"poses invalid; max {report.summary['violation_deg_max']:.2f}°"
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def plot_pose_directions(
    report, poses, path, *, limiter, limb_axis=None, neutral=None, title: str | None = None
) -> None:
    """Recorded limb directions about the neutral direction, green where valid and red
    where not, with the boundary: the cone's rim, or the map's nodes and their hull."""
    from .som.limiter import SOMLimiter, limiter_axis

    plt = pyplot()
    la = poses.limb_axis if limb_axis is None else np.asarray(limb_axis, dtype=float)
    if la is None:
        la = limiter_axis(limiter)
    la = la / np.linalg.norm(la)
    if neutral is None:
        neutral = poses.neutral
    n_q = quat.identity() if neutral is None else quat.normalize(neutral)
    centre = quat.rotate(n_q, la)
    d = quat.rotate(poses.quats, np.broadcast_to(la, poses.quats.shape[:-1] + (3,)))
    xy = _azimuthal_about(d, centre)
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.scatter(*xy[report.valid].T, s=4, color="seagreen", label="valid")
    ax.scatter(*xy[~report.valid].T, s=6, color="crimson", label="invalid")
    phi = np.linspace(0, 2 * np.pi, 200)
    if isinstance(limiter, SwingCone):
        h = limiter.half_angle_deg
        ax.plot(h * np.cos(phi), h * np.sin(phi), color="k", lw=1.5, label="cone")
    elif isinstance(limiter, SOMLimiter):
        nodes = quat.normalize(limiter.som.weights)
        nd = quat.rotate(quat.multiply(n_q, nodes), np.broadcast_to(la, nodes.shape[:-1] + (3,)))
        nxy = _azimuthal_about(nd, centre)
        ax.scatter(*nxy.T, s=3, color="navy", alpha=0.5, label="map nodes")
        ax.plot(*_hull(nxy).T, color="k", lw=1.2, label="boundary estimate (hull of nodes)")
    lim = max(np.abs(xy).max(), 10.0) * 1.1
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("swing (°)")
    ax.set_ylabel("swing (°)")
    ax.set_title(literal_text(title) if title else "limb directions about the neutral direction")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
