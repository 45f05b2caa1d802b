"""Reproduce the paper's Figure 2 (a-d), the output-grid sweep, and check its six claims.

Each point is the MSE (R^4, ``w >= 0``, mean over the test patterns of ``|out - ideal|^2``)
of the map's answer against the exact ideal correction, on the balanced test set, as
mean and standard deviation over seeds. Maps of equal shape are trained together with
:func:`jointlimit.som.network.train_many`.

Sweeps (method.md, "Claims to reproduce"):

(a) MSE against interpolation nodes 0..6 for average, weighted and geometric, with the
    discrete SOM as reference, at the default 45° cone;
(b) MSE against the cone's half-angle (15°..90°; the paper's "range" read as the apex
    angle is twice the half-angle, so both readings fall in the sweep) for discrete and
    each method with 2 nodes;
(c) MSE against training patterns;
(d) MSE against batch size, once for each update semantics;
plus the output grid (2x2 .. 26x26).

Interpretations (method.md points 1, 3, 5, 6, 7) that change a curve are run both ways:
eq 7 normalised or literal, eq 8 bounded/topological or as printed (projection), the
answer normalised or raw, and both batch semantics.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..errors import Error
from ..geometry import quaternion as quat
from ..geometry.cone import SwingCone
from ..plot import pyplot, save_figure
from ..som.datasets import test_set, training_swings
from ..som.network import SOM, SOMConfig, train_many
from ..som.output import METHODS, OutputSpec, output

__all__ = ["Preset", "FULL", "QUICK", "reproduce", "evaluate_claims", "mse", "from_points"]


#: Largest mean square error ``from_points`` reads: outputs near the unit sphere lie
#: within 2 of the ideal (a square error of 4); past this the figure's axes overflow.
MAX_POINT_MSE = 1e6
#: Columns ``from_points`` needs in a ``points.csv``.
POINT_COLUMNS = ("sweep", "x", "series", "seed", "mse", "mse_raw")


class PointsFileError(Error, ValueError):
    """A ``points.csv`` that cannot be read back (missing columns, bad numbers)."""


@dataclasses.dataclass(frozen=True)
class Preset:
    """Which points to run. ``FULL`` is the paper's; ``QUICK`` is a smoke run."""

    seeds: int = 5
    epochs: int = 1000
    nodes: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6)
    half_angles: tuple[float, ...] = (15.0, 30.0, 45.0, 60.0, 75.0, 90.0)
    patterns: tuple[int, ...] = (500, 1000, 2000, 3000, 4000, 5000, 6000)
    batch_sizes: tuple[int, ...] = (8, 16, 32, 64, 128, 256, 512, 1024)
    grids: tuple[int, ...] = (2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26)
    test_patterns: int = 6000
    default_patterns: int = 1000
    default_half_angle: float = 45.0
    default_grid: int = 25


FULL = Preset()
QUICK = Preset(
    seeds=2,
    epochs=40,
    nodes=(0, 1, 2, 3),
    half_angles=(15.0, 45.0, 90.0),
    patterns=(500, 2000),
    batch_sizes=(8, 128, 1024),
    grids=(2, 8, 25),
    test_patterns=1200,
)

# The series of each sweep: label -> output spec.
_METHODS_2 = {
    "discrete": OutputSpec("discrete"),
    "average": OutputSpec("average", 2),
    "weighted": OutputSpec("weighted", 2),
    "geometric": OutputSpec("geometric", 2),
    "geometric-bounded": OutputSpec("geometric", 2, geometric="bounded"),
    "geometric-projection": OutputSpec("geometric", 2, geometric="projection"),
    "weighted-literal": OutputSpec("weighted", 2, weighting="literal"),
}

#: The series each sweep of :func:`reproduce` writes (what ``points.csv`` may hold).
SERIES = {
    "nodes": tuple(_METHODS_2),
    "range": tuple(_METHODS_2),
    "patterns": tuple(_METHODS_2),
    "batch": tuple(
        f"{m} ({sem})" for m in ("discrete", "geometric") for sem in ("minibatch", "epoch")
    ),
    "grid": ("discrete", "geometric", "weighted"),
}

#: Readings of the paper that change a curve: name -> (series substitutions, MSE key).
INTERPRETATIONS = {
    "default": ({}, "mse"),
    "eq 8 bounded": ({"geometric": "geometric-bounded"}, "mse"),
    "eq 8 as printed": ({"geometric": "geometric-projection"}, "mse"),
    # Literal eq 7 only scales the answer (its weights sum to n), so it shows on the raw
    # output alone.
    "eq 7 as printed": ({"weighted": "weighted-literal"}, "mse_raw"),
    "raw output": ({}, "mse_raw"),
}


def _node_series(n: int) -> dict[str, OutputSpec]:
    return {
        "average": OutputSpec("average", n),
        "weighted": OutputSpec("weighted", n),
        "weighted-literal": OutputSpec("weighted", n, weighting="literal"),
        "geometric": OutputSpec("geometric", n),
        "geometric-bounded": OutputSpec("geometric", n, geometric="bounded"),
        "geometric-projection": OutputSpec("geometric", n, geometric="projection"),
    }


def mse(out: np.ndarray, ideal: np.ndarray) -> float:
    """The paper's MSE: mean over patterns of ``|out - ideal|^2`` on ``w >= 0``."""
    return float(np.mean(np.sum((quat.canonical(out) - quat.canonical(ideal)) ** 2, axis=-1)))


def _score(som: SOM, test, spec: OutputSpec) -> dict:
    raw = output(
        som.weights,
        test.inputs,
        dataclasses.replace(spec, normalize=False),
        rows=som.rows,
        cols=som.cols,
        backend="jax",
    )
    norm = raw / np.maximum(np.linalg.norm(raw, axis=-1, keepdims=True), 1e-12)
    return {"mse": mse(norm, test.ideal), "mse_raw": mse(raw, test.ideal)}


def _train(
    cones: Sequence[SwingCone], patterns: int, config: SOMConfig, seeds: Sequence[int]
) -> list[SOM]:
    """One map per (cone, seed) pair, all of equal shape, in one call."""
    data = np.stack(
        [training_swings(c, patterns, seed=s) for c, s in zip(cones, seeds, strict=True)]
    )
    return train_many(data, config, seeds=list(seeds))


class _Points:
    def __init__(self):
        self.rows: list[dict] = []

    def add(self, sweep: str, x, series: str, seed: int, scores: dict, **extra) -> None:
        self.rows.append(
            {"sweep": sweep, "x": x, "series": series, "seed": seed, **scores, **extra}
        )


def reproduce(
    preset: Preset = FULL,
    *,
    progress: Callable[[int, int], None] | None = None,
    seeds: int | None = None,
) -> dict:
    """Run every sweep of ``preset``.

    Returns:
        ``{"points": per-seed rows, "curves": mean/std rows, "claims": [...],
        "seconds": s, "preset": preset}``.
    """
    if seeds is not None:
        preset = dataclasses.replace(preset, seeds=seeds)
    t0 = time.perf_counter()
    seed_list = list(range(preset.seeds))
    base = SOMConfig(rows=preset.default_grid, cols=preset.default_grid, epochs=preset.epochs)
    pts = _Points()
    stages = (
        4
        + len(preset.half_angles)
        + len(preset.patterns)
        + len(preset.grids)
        + len(preset.batch_sizes)
    )
    done = [0]

    def tick():
        done[0] += 1
        if progress is not None:
            progress(done[0], stages)

    cone = SwingCone(preset.default_half_angle)
    test = test_set(cone, preset.test_patterns)
    # (a) nodes
    maps = _train([cone] * preset.seeds, preset.default_patterns, base, seed_list)
    tick()
    for s, som in zip(seed_list, maps, strict=True):
        d = _score(som, test, OutputSpec("discrete"))
        for n in preset.nodes:
            pts.add("nodes", n, "discrete", s, d)
            for label, spec in _node_series(n).items():
                pts.add("nodes", n, label, s, d if n == 0 else _score(som, test, spec))
    tick()
    # (b) range
    for h in preset.half_angles:
        c = SwingCone(h)
        t = test_set(c, preset.test_patterns)
        for s, som in zip(
            seed_list,
            _train([c] * preset.seeds, preset.default_patterns, base, seed_list),
            strict=True,
        ):
            for label, spec in _METHODS_2.items():
                pts.add("range", h, label, s, _score(som, t, spec), apex_deg=2 * h)
        tick()
    # (c) patterns
    for n in preset.patterns:
        for s, som in zip(
            seed_list, _train([cone] * preset.seeds, n, base, seed_list), strict=True
        ):
            for label, spec in _METHODS_2.items():
                pts.add("patterns", n, label, s, _score(som, test, spec))
        tick()
    # (d) batch size, both semantics. In "epoch" mode the batch size changes nothing in
    # the arithmetic (tests check it), so its maps are trained once and scored per size.
    epoch_maps = maps
    for b in preset.batch_sizes:
        cfg = dataclasses.replace(base, update="minibatch", batch_size=b)
        mb = _train([cone] * preset.seeds, preset.default_patterns, cfg, seed_list)
        for s, som_mb, som_ep in zip(seed_list, mb, epoch_maps, strict=True):
            for label in ("discrete", "geometric"):
                spec = _METHODS_2[label]
                pts.add("batch", b, f"{label} (minibatch)", s, _score(som_mb, test, spec))
                pts.add("batch", b, f"{label} (epoch)", s, _score(som_ep, test, spec))
        tick()
    # output grid
    for g in preset.grids:
        cfg = dataclasses.replace(base, rows=g, cols=g, sigma0=None)
        for s, som in zip(
            seed_list,
            _train([cone] * preset.seeds, preset.default_patterns, cfg, seed_list),
            strict=True,
        ):
            for label in ("discrete", "geometric", "weighted"):
                pts.add("grid", g, label, s, _score(som, test, _METHODS_2[label]))
        tick()
    curves = _curves(pts.rows)
    claims = evaluate_claims(curves, preset)
    tick()
    tick()
    return {
        "points": pts.rows,
        "curves": curves,
        "claims": claims,
        "seconds": time.perf_counter() - t0,
        "preset": dataclasses.asdict(preset),
    }


#: What x a run writes in each sweep: (words, least, most, whole number); the range
#: sweep's half-angle lies above its least.
_X_DOMAIN = {
    "nodes": ("a whole number of runner-up nodes from 0 to 10000", 0.0, 1e4, True),
    "range": ("a half-angle in degrees above 0 and at most 180", 0.0, 180.0, False),
    "patterns": ("a whole number of patterns from 1 to 1e9", 1.0, 1e9, True),
    "batch": ("a whole batch size from 1 to 1e9", 1.0, 1e9, True),
    "grid": ("a whole grid side from 1 to 10000", 1.0, 1e4, True),
}


def from_points(path: Path, seconds: float | None = None) -> dict:
    """Rebuild a result (curves, claims) from a run's ``points.csv``, without training."""
    from ..files import read_csv

    def err(msg: str) -> PointsFileError:
        return PointsFileError(f"{path}: {msg}")

    header, lines = read_csv(path, err, required=POINT_COLUMNS)
    rows = []
    seen: dict[tuple, int] = {}  # a point's key -> its line
    for line, fields in lines:
        if len(fields) != len(header):
            raise err(f"line {line}: {len(fields)} fields, the header has {len(header)}")
        r = dict(zip(header, fields, strict=True))
        try:
            x, seed = float(r["x"]), int(r["seed"])
            mse, mse_raw = float(r["mse"]), float(r["mse_raw"])
        except ValueError:
            raise err(f"line {line}: x, seed, mse and mse_raw must be numbers") from None
        if not math.isfinite(x):
            raise err(f"line {line}: x must be finite")
        domain = _X_DOMAIN.get(r["sweep"])
        if domain is not None:
            what, lo, hi, whole = domain
            above = x > lo if r["sweep"] == "range" else x >= lo  # (a half-angle above 0)
            if not (above and x <= hi and (x.is_integer() or not whole)):
                raise err(
                    f"line {line}: x of the {r['sweep']} sweep must be {what}; got {r['x']!r}"
                )
        for name, v in (("mse", mse), ("mse_raw", mse_raw)):
            if not 0.0 <= v <= MAX_POINT_MSE:  # (NaN too) a mean square error
                raise err(
                    f"line {line}: {name} must be a number from 0 to {MAX_POINT_MSE:g} (a "
                    f"mean square error of quaternions); got {r[name]!r}"
                )
        apex = r.get("apex_deg", "")
        if apex != "":  # the range sweep's apex angle, 2 x
            try:
                ok = float(apex) == 2.0 * x
            except ValueError:
                ok = False
            if not ok or r["sweep"] != "range":
                raise err(
                    f"line {line}: apex_deg must be twice x in the range sweep, else empty; "
                    f"got {apex!r}"
                )
        if r["sweep"] not in SERIES:
            raise err(f"line {line}: no sweep {r['sweep']!r}; a run writes {', '.join(SERIES)}")
        if r["series"] not in SERIES[r["sweep"]]:
            raise err(
                f"line {line}: no series {r['series']!r} in the {r['sweep']} sweep; a run "
                f"writes {', '.join(SERIES[r['sweep']])}"
            )
        key = (r["sweep"], x, r["series"], seed)
        if key in seen:
            raise err(
                f"line {line}: the point ({r['sweep']}, x {r['x']}, {r['series']}, seed "
                f"{seed}) is also on line {seen[key]}"
            )
        seen[key] = line
        rows.append(
            {
                **r,
                "x": int(x) if x.is_integer() else x,
                "seed": seed,
                "mse": mse,
                "mse_raw": mse_raw,
            }
        )
    if not rows:
        raise err("no points")
    seeds = len({r["seed"] for r in rows})
    preset = dataclasses.replace(FULL, seeds=seeds)
    curves = _curves(rows)
    return {
        "points": rows,
        "curves": curves,
        "claims": evaluate_claims(curves, preset),
        "seconds": math.nan if seconds is None else seconds,
        "preset": dataclasses.asdict(preset),
    }


def _curves(rows: Sequence[dict]) -> list[dict]:
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["sweep"], r["x"], r["series"]), []).append(r)
    out = []
    for (sweep, x, series), rs in groups.items():
        m = np.array([r["mse"] for r in rs])
        raw = np.array([r["mse_raw"] for r in rs])
        out.append(
            {
                "sweep": sweep,
                "x": x,
                "series": series,
                "n": len(rs),
                "mse": float(m.mean()),
                "mse_std": float(m.std()),
                "mse_raw": float(raw.mean()),
                "mse_raw_std": float(raw.std()),
            }
        )
    return out


def _curve(curves, sweep: str, series: str, key: str = "mse") -> tuple[np.ndarray, np.ndarray]:
    pts = sorted((c["x"], c[key]) for c in curves if c["sweep"] == sweep and c["series"] == series)
    if not pts:
        return np.zeros(0), np.zeros(0)
    x, y = zip(*pts, strict=True)
    return np.array(x, dtype=float), np.array(y)


def _at(curves, sweep, series, x, key="mse") -> float:
    xs, ys = _curve(curves, sweep, series, key)
    hit = np.flatnonzero(xs == x)
    return float(ys[hit[0]]) if len(hit) else math.nan


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 2:
        return math.nan
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


def evaluate_claims(
    curves: Sequence[dict],
    preset: Preset,
    key: str = "mse",
    substitute: dict[str, str] | None = None,
) -> list[dict]:
    """Each of the paper's six claims with ``holds`` and the numbers that decide it.

    The decision rules are stated in each claim's ``rule``. ``substitute`` reads another
    series in place of one (``{"geometric": "geometric-bounded"}``), for the
    interpretations of :data:`INTERPRETATIONS`; ``key`` picks normalised or raw MSE.
    """
    c = list(curves)
    for name, other in (substitute or {}).items():
        c = [r for r in c if r["series"] != name]
        c += [dict(r, series=name) for r in curves if r["series"] == other]
    few = [n for n in preset.nodes if 1 <= n <= 2]
    disc = _at(c, "nodes", "discrete", 0, key)
    methods = ("average", "weighted", "geometric")
    claims = []

    at_few = {m: {n: _at(c, "nodes", m, n, key) for n in few} for m in methods}
    claims.append(
        {
            "claim": "(1) every interpolation beats the discrete SOM with few nodes",
            "rule": "MSE of average, weighted and geometric at 1 and 2 nodes < discrete MSE",
            "holds": bool(all(v < disc for d in at_few.values() for v in d.values())),
            "numbers": {"discrete": disc, **{m: at_few[m] for m in methods}},
        }
    )
    n2 = 2 if 2 in preset.nodes else max(few, default=1)
    g, w, a = (_at(c, "nodes", m, n2, key) for m in ("geometric", "weighted", "average"))
    claims.append(
        {
            "claim": "(2) geometric < weighted < average in MSE",
            "rule": f"at {n2} nodes: MSE geometric < weighted < average",
            "holds": bool(g < w < a),
            "numbers": {"geometric": g, "weighted": w, "average": a, "nodes": n2},
        }
    )
    slopes = {}
    for m in ("average", "weighted"):
        x, y = _curve(c, "nodes", m, key)
        sel = x >= 1
        slopes[m] = float(np.polyfit(x[sel], y[sel], 1)[0]) if sel.sum() >= 2 else math.nan
    xg, yg = _curve(c, "nodes", "geometric", key)
    g_by_n = dict(zip(xg.tolist(), yg.tolist(), strict=True))
    g_improves = g_by_n.get(2, math.nan) < min(g_by_n.get(1, math.inf), g_by_n.get(0, math.inf))
    beyond = [v for n, v in g_by_n.items() if n > 2]
    g_flat = bool(beyond) and all(abs(v - g_by_n[2]) <= 0.1 * g_by_n[2] for v in beyond)
    claims.append(
        {
            "claim": "(3) average and weighted get worse as nodes are added; geometric improves "
            "up to two nodes and is flat after",
            "rule": "least-squares slope of MSE over nodes >= 1 is > 0 for average and weighted; "
            "geometric MSE at 2 nodes < at 0 and 1; geometric at every n > 2 within 10% "
            "of its value at 2",
            "holds": bool(
                slopes["average"] > 0 and slopes["weighted"] > 0 and g_improves and g_flat
            ),
            "numbers": {
                "slope_average": slopes["average"],
                "slope_weighted": slopes["weighted"],
                "geometric_by_nodes": g_by_n,
                "geometric_at_2": g_by_n.get(2, math.nan),  # (NaN without it: undecided)
                "geometric_improves_to_2": bool(g_improves),
                "geometric_flat_after_2": bool(g_flat),
            },
        }
    )
    xr, dr = _curve(c, "range", "discrete", key)
    xgr, gr = _curve(c, "range", "geometric", key)
    rho = _spearman(xr, dr)
    if len(dr) and np.array_equal(xr, xgr):
        gain = (dr - gr) / dr
    else:  # no geometric point at some half-angle: the gain is not known (undecided)
        gain = np.full(max(len(dr), 1), math.nan)
    claims.append(
        {
            "claim": "(4) MSE grows with the range, and interpolation (geometric most) helps more "
            "at larger ranges",
            "rule": "Spearman rank correlation of discrete MSE with half-angle > 0.8, and the "
            "relative gain of geometric over discrete at the largest half-angle > at the "
            "smallest",
            "holds": bool(rho > 0.8 and len(gain) >= 2 and gain[-1] > gain[0]),
            "numbers": {
                "half_angles": xr.tolist(),
                "discrete": dr.tolist(),
                "geometric": gr.tolist(),
                "spearman": rho,
                "relative_gain": gain.tolist(),
            },
        }
    )
    xp, dp = _curve(c, "patterns", "discrete", key)
    spread = float((dp.max() - dp.min()) / dp.mean()) if len(dp) else math.nan
    claims.append(
        {
            "claim": "(5) training-set size matters little",
            "rule": "(max - min) / mean of discrete MSE over the pattern counts < 0.25",
            "holds": bool(spread < 0.25),
            "numbers": {
                "patterns": xp.tolist(),
                "discrete": dp.tolist(),
                "relative_spread": spread,
            },
        }
    )
    res = {}
    for sem in ("minibatch", "epoch"):
        xb, yb = _curve(c, "batch", f"discrete ({sem})", key)
        half = preset.default_patterns // 2
        small = yb[0] if len(yb) else math.nan
        at_half = float(np.interp(half, xb, yb)) if len(yb) else math.nan
        last = yb[-1] if len(yb) else math.nan
        drop = small - at_half
        res[sem] = {
            "batch_sizes": xb.tolist(),
            "discrete": yb.tolist(),
            # (NaN without points: the claim is then not decided, below)
            "smallest_batch_mse": float(small),
            "half_data_mse": float(at_half),
            "improves": bool(drop > 0.05 * small),
            "levels_off": bool(abs(last - at_half) <= max(0.25 * abs(drop), 0.02 * at_half)),
        }
    claims.append(
        {
            "claim": "(6) larger batches help, levelling off as the batch approaches half the data "
            "set",
            "rule": "with minibatch semantics: discrete MSE at the smallest batch exceeds that at "
            "N/2 by > 5%, and from N/2 to the largest batch it changes by <= 25% of that "
            "drop; reported for epoch semantics too, where batch size changes nothing",
            "holds": bool(res["minibatch"]["improves"] and res["minibatch"]["levels_off"]),
            "numbers": res,
        }
    )
    for claim in claims:  # a claim whose numbers are missing is not decided either way
        if any(not math.isfinite(v) for v in _numbers_of(claim["numbers"])):
            claim["holds"] = None
    return claims


def _numbers_of(value) -> list[float]:
    """Every float in a claim's (nested) numbers; ints and flags are not data."""
    if isinstance(value, dict):
        return [v for item in value.values() for v in _numbers_of(item)]
    if isinstance(value, list | tuple):
        return [v for item in value for v in _numbers_of(item)]
    return [value] if isinstance(value, float) else []


def verdict(holds) -> str:
    """A claim's ``holds`` in a table: yes, no, or no data (a sweep it needs is missing)."""
    return "no data" if holds is None else ("yes" if holds else "no")


# ------------------------------------------------------------------------------ outputs
_ALL_METHODS = list(METHODS)  # a curve per interpretation
_PANELS = {
    "nodes": ("(a) interpolation nodes", "runner-up nodes", False, _ALL_METHODS),
    "range": ("(b) cone half-angle (apex = 2x)", "half-angle (degrees)", False, _ALL_METHODS),
    "patterns": ("(c) training patterns", "patterns", False, _ALL_METHODS),
    "batch": (
        "(d) batch size",
        "batch size",
        True,
        ["discrete (minibatch)", "geometric (minibatch)", "discrete (epoch)", "geometric (epoch)"],
    ),
}


def _save(fig, path: Path) -> None:
    save_figure(fig, path, dpi=80)


def _draw(ax, curves, sweep, series, key="mse", **kw):
    pts = sorted(
        (c["x"], c[key], c[f"{key}_std"])
        for c in curves
        if c["sweep"] == sweep and c["series"] == series
    )
    if not pts:
        return
    x, y, e = (np.array(v, dtype=float) for v in zip(*pts, strict=True))
    ax.errorbar(x, y, yerr=e, capsize=2, marker="o", ms=3, lw=1.2, label=series, **kw)


def plot_figure2(curves, path: Path, key: str = "mse") -> None:
    """Four panels laid out like the paper's Figure 2."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5))
    for ax, (sweep, (title, xlabel, logx, series)) in zip(axes.flat, _PANELS.items(), strict=True):
        for s in series:
            _draw(ax, curves, sweep, s, key, ls="--" if "(epoch)" in s else "-")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("MSE" if key == "mse" else "MSE (raw output)")
        if logx:
            ax.set_xscale("log", base=2)
        ax.grid(alpha=0.3)
        _legend(ax)
    fig.suptitle(
        "Figure 2 reproduced: mean ± s.d. over seeds, 6000-pattern test set"
        if key == "mse"
        else "Figure 2 on the unnormalised output"
    )
    fig.tight_layout()
    _save(fig, path)


def plot_interpretations(curves, out: Path) -> list[str]:
    """One PNG per interpretation choice, both readings side by side."""
    plt = pyplot()
    files = []
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    _panel(axes[0], curves, "nodes", ("weighted", "weighted-literal"), key="mse_raw")
    axes[0].set_title("eq 7 on the raw output: normalised vs as printed")
    _panel(axes[1], curves, "nodes", ("geometric", "geometric-bounded", "geometric-projection"))
    axes[1].set_title("eq 8: topological / bounded vs as printed")
    for s in ("average", "weighted", "geometric"):
        _draw(axes[2], curves, "nodes", s, key="mse")
        _draw(axes[2], curves, "nodes", s, key="mse_raw", ls=":")
    axes[2].set_title("output normalised (solid) vs raw (dotted)")
    for ax in axes:
        ax.set_xlabel("runner-up nodes")
    files.append(_finish(fig, axes, out / "interpretations_nodes.png"))

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    _panel(axes[0], curves, "grid", ("discrete", "weighted", "geometric"))
    axes[0].set_title("output grid sweep (side x side nodes)")
    axes[0].set_xlabel("grid side")
    for s in ("discrete", "geometric", "geometric-bounded"):
        _draw(axes[1], curves, "range", s)
    axes[1].set_title("range: half-angle (bottom) and apex angle (top) readings")
    axes[1].set_xlabel("half-angle (degrees)")
    sec = axes[1].secondary_xaxis("top", functions=(lambda h: 2 * h, lambda a: a / 2))
    sec.set_xlabel("apex angle (degrees)")
    files.append(_finish(fig, axes, out / "grid_and_range.png"))
    return files


def _panel(ax, curves, sweep, series, key="mse") -> None:
    """Curves of ``series`` along ``sweep`` on a log scale."""
    for s in series:
        _draw(ax, curves, sweep, s, key=key)
    ax.set_yscale("log")


def _legend(ax) -> None:
    """The axes' legend, where it has curves (a points file may lack a sweep)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def _finish(fig, axes, path: Path) -> str:
    """MSE axes with grid and legend, laid out and written to ``path``; its name."""
    for ax in axes:
        ax.set_ylabel("MSE")
        ax.grid(alpha=0.3)
        _legend(ax)
    fig.tight_layout()
    _save(fig, path)
    return path.name


def write_outputs(result: dict, out: Path) -> list[str]:
    """CSV of every point, claims.json, the PNGs and reproduction.md, into ``out``."""
    import csv
    import io
    import json

    from ..files import atomic_output, json_ready

    out = Path(out)
    files = []
    for name, rows in (("points.csv", result["points"]), ("curves.csv", result["curves"])):
        buf = io.StringIO()
        keys = list(dict.fromkeys(k for r in rows for k in r))
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
        with atomic_output(out / name, "w") as f:
            f.write(buf.getvalue())
        files.append(name)
    with atomic_output(out / "claims.json", "w") as f:
        json.dump(json_ready(result["claims"]), f, indent=2, allow_nan=False)
    files.append("claims.json")
    plot_figure2(result["curves"], out / "figure2.png")
    plot_figure2(result["curves"], out / "figure2_raw.png", key="mse_raw")
    files += ["figure2.png", "figure2_raw.png"]
    files += plot_interpretations(result["curves"], out)
    with atomic_output(out / "reproduction.md", "w") as f:
        f.write(report_markdown(result))
    files.append("reproduction.md")
    return files


def claims_matrix(curves, preset: Preset) -> dict[str, list[bool]]:
    """Whether each claim holds under each reading of :data:`INTERPRETATIONS`."""
    return {
        name: [c["holds"] for c in evaluate_claims(curves, preset, key, subs)]
        for name, (subs, key) in INTERPRETATIONS.items()
    }


def matrix_table(matrix: dict[str, list[bool]]) -> str:
    names = list(matrix)
    lines = ["| claim | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for i in range(6):
        lines.append(f"| ({i + 1}) | " + " | ".join(verdict(matrix[n][i]) for n in names) + " |")
    return "\n".join(lines)


def claims_table(claims) -> str:
    lines = ["| claim | holds | rule |", "|---|---|---|"]
    for c in claims:
        lines.append(f"| {c['claim']} | {verdict(c['holds'])} | {c['rule']} |")
    return "\n".join(lines)


def report_markdown(result: dict) -> str:
    """The report: settings, the figures, the claims table (the discussion is added to the
    committed copy in docs/ by hand, from the numbers here)."""
    p = result["preset"]
    preset = Preset(**{k: tuple(v) if isinstance(v, list) else v for k, v in p.items()})
    matrix = claims_matrix(result["curves"], preset)
    secs = result["seconds"]
    run_time = (
        f"Run time {secs:.0f} s."
        if math.isfinite(secs)
        else "Re-derived from an earlier run's points."
    )
    settings = (
        f"Settings: {p['seeds']} seeds per point, {p['epochs']} epochs, "
        f"{p['default_grid']}x{p['default_grid']} grid, {p['default_patterns']} training "
        f"patterns, a {p['test_patterns']}-pattern test set, {p['default_half_angle']:g}° "
        "half-angle where not varied."
    )
    if not math.isfinite(secs):  # points.csv records the seeds, not the training's settings
        settings = (
            f"Settings: {p['seeds']} seeds per point; the rest as the run that made the "
            "points (points.csv does not record its epochs, patterns or test set)."
        )
    return f"""# Reproduction of Figure 2

{settings} {run_time}

![Figure 2](figure2.png)

![Figure 2, raw output](figure2_raw.png)

![Interpretations over the node sweep](interpretations_nodes.png)

![Grid sweep and range readings](grid_and_range.png)

## Claims (normalised output)

{claims_table(result["claims"])}

## Which readings change a claim

Each column re-decides the six claims with one of the paper's ambiguous points read the
other way (method.md): the geometric series taken as the bounded variant or as eq 8 is
printed, the weighted series as eq 7 is printed, or the MSE taken on the raw
(unnormalised) output. Batch semantics are inside claim 6 (its numbers give both), and
the range reading only relabels the x axis of (b) (apex = 2 x half-angle).

{matrix_table(matrix)}
"""
