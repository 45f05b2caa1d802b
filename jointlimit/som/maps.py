"""Saved maps: a pickle-free ``.npz`` holding a trained :class:`~jointlimit.som.network.SOM`.

Layout (format version 1), every entry a plain array:

==================  =========================================================
``format``          the string ``"jointlimit-som"``
``format_version``  integer, 1
``library_version`` the ``jointlimit`` version that wrote it
``weights``         ``(rows * cols, 4)`` float node weights
``grid``            ``(2,)`` integer ``rows, cols``
``config``          JSON of the :class:`~jointlimit.som.network.SOMConfig`
``source``          JSON description of the training data (``{}`` if unknown)
``threshold``       ``(0,)`` or ``(1,)`` float, the calibrated validity threshold
``qe_history``      ``(epochs,)`` or ``(0,)`` float, quantization error per epoch
``boundary``        optional: ``(rows * cols, C)`` float, the learned boundary's table
                    (:mod:`jointlimit.som.boundary`) cut after its last used facet
``boundary_params`` optional, with ``boundary``: ``(2,)`` float ``margin_deg, patch``
``boundary_core``   optional, with ``boundary``: its core (the same pieces with a share
                    of the margin, :attr:`~jointlimit.som.boundary.Boundary.core`),
                    the table's shape
==================  =========================================================

A map without the optional entries (as written before they existed) loads with no
boundary, and its limiters judge by the threshold.

Writing goes to a temporary file beside the target, then renames it, so a reader never
sees a half-written map. Loading goes through the bounded reader
:func:`jointlimit.files.read_npz` (every header checked before allocation, no entry over
:data:`MAX_ENTRY_BYTES`, no archive inflating far beyond its size, JSON depth- and
size-limited), checks every entry, and raises :class:`MapFileError` naming the file and
the problem. Every member must be a readable array (a corrupt optional entry is an
error, never silently dropped); readable entries this version does not know are
ignored, so a later version may add fields.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import Error
from ..files import atomic_output, checked_input, load_json, named, path_text, read_npz
from ..version import __version__
from .boundary import (
    MAX_MARGIN_DEG,
    MAX_PATCH,
    ROW,
    T_CENTRE,
    T_NF,
    T_PLANES,
    T_REACH,
    Boundary,
    table_problem,
)
from .network import SOM, SOMConfig, SOMError, SOMTypeError, check_node_norms

__all__ = [
    "save_map",
    "load_map",
    "MapFileError",
    "FORMAT",
    "FORMAT_VERSION",
    "default_map_path",
    "models_dir",
]

FORMAT = "jointlimit-som"
FORMAT_VERSION = 1
_REQUIRED = (
    "format",
    "format_version",
    "library_version",
    "weights",
    "grid",
    "config",
    "source",
    "threshold",
    "qe_history",
)
#: Largest array accepted in a map file (64 MiB: a 1000 x 1000 grid's weights are 32 MB).
MAX_ENTRY_BYTES = 64 << 20


class MapFileError(Error, ValueError):
    """A saved map is missing, corrupt, or does not describe a valid map."""


def save_map(som: SOM, path) -> Path:
    """Write ``som`` to ``path`` (no suffix is added) atomically; return the path."""
    if not isinstance(som, SOM):
        raise SOMTypeError(f"som must be a jointlimit.som.network.SOM; got {type(som).__name__}")
    path = Path(path_text(path, "map file", MapFileError))
    check_node_norms(
        np.asarray(som.weights, dtype=np.float64).reshape(-1, 4),
        lambda m: MapFileError(f"{path}: {m}"),
        "; not saved, as load_map would refuse it (training left nodes far inside the "
        "sphere: too few or too scattered orientations for the grid, or a neighbourhood "
        "too narrow to move the nodes; train a smaller grid or other settings)",
    )
    b = som.boundary
    if b is not None and not _params_ok(b.margin_deg, float(b.patch)):
        # load_map would refuse the file: say so now, before anything is written
        raise MapFileError(
            f"{path}: the map's boundary (margin {b.margin_deg:g} deg, patch {b.patch}) "
            f"needs a margin in [0, {MAX_MARGIN_DEG:g}] deg and a patch in [4, {MAX_PATCH}] "
            "to be saved (a wider margin is no boundary of the data)"
        )
    qe = np.zeros(0) if som.qe_history is None else np.asarray(som.qe_history, np.float64)
    arrays = {
        "format": np.array(FORMAT),
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "library_version": np.array(__version__),
        "weights": np.asarray(som.weights, dtype=np.float64),
        "grid": np.array([som.rows, som.cols], dtype=np.int64),
        "config": np.array(json.dumps(som.config.to_dict(), sort_keys=True)),
        "source": np.array(json.dumps(som.source or {}, sort_keys=True)),
        "threshold": np.zeros(0) if som.threshold is None else np.array([som.threshold]),
        "qe_history": qe,
    }
    if som.boundary is not None:
        t = som.boundary.table
        used = T_PLANES + 4 * int(t[:, T_NF].max(initial=0))
        arrays["boundary"] = np.array(t[:, :used])
        if som.boundary.core is not None:
            arrays["boundary_core"] = np.array(som.boundary.core[:, :used])
        arrays["boundary_params"] = np.array([som.boundary.margin_deg, float(som.boundary.patch)])
    with atomic_output(path) as f:
        np.savez(f, **arrays)
    return path


def _text(z, key: str, err) -> str:
    a = z[key]
    if a.shape != () or a.dtype.kind != "U":
        raise err(f"entry {key!r} must be a string, got dtype {a.dtype} shape {a.shape}")
    return str(a)


def _json(z, key: str, err) -> dict:
    return load_json(_text(z, key, err), err, what=f"entry {key!r}")


def _float_array(z, key: str, err, ndim: int) -> np.ndarray:
    a = z[key]
    if a.dtype.kind != "f" or a.ndim != ndim:
        raise err(
            f"entry {key!r} must be a {ndim}-d float array; got dtype {a.dtype} shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise err(f"entry {key!r} holds NaN or infinite values")
    return a


def load_map(path) -> SOM:
    """Read a map written by :func:`save_map`.

    Raises:
        MapFileError: the file is missing, not an ``.npz``, needs pickle, lacks an entry,
            or holds values of the wrong type, shape, or range, or that disagree.
    """
    path = checked_input(path, "map", named(MapFileError))

    def err(msg: str) -> MapFileError:
        return MapFileError(f"{path}: {msg}")

    z = read_npz(path, err, max_bytes=MAX_ENTRY_BYTES)  # every member must be readable
    missing = [k for k in _REQUIRED if k not in z]
    if missing:
        raise err(f"missing entries {missing}; is this a jointlimit map?")
    return _parse(z, err)


def _parse(z, err) -> SOM:
    if _text(z, "format", err) != FORMAT:
        raise err(f"format is {str(z['format'])!r}, expected {FORMAT!r}")
    v = z["format_version"]
    if v.shape != () or v.dtype.kind not in "iu":
        raise err("format_version must be an integer")
    if int(v) != FORMAT_VERSION:
        raise err(
            f"format version {int(v)} is not supported (this library reads "
            f"{FORMAT_VERSION}; written by jointlimit {_text(z, 'library_version', err)})"
        )
    grid = z["grid"]
    if grid.shape != (2,) or grid.dtype.kind not in "iu" or np.any(grid < 1):
        raise err(f"grid must be two positive integers; got {grid!r}")
    rows, cols = (int(g) for g in grid)
    try:
        config = SOMConfig.from_dict(_json(z, "config", err))
    except (TypeError, ValueError) as exc:
        if isinstance(exc, MapFileError):
            raise
        raise err(f"invalid config: {exc}") from None
    if (config.rows, config.cols) != (rows, cols):
        raise err(f"grid {rows}x{cols} disagrees with the config's {config.rows}x{config.cols}")
    w = _float_array(z, "weights", err, 2)
    if w.shape != (rows * cols, 4):
        raise err(
            f"weights have shape {w.shape}, expected ({rows * cols}, 4) for a {rows}x{cols} grid"
        )
    _check_weights(w, err)
    thr = _float_array(z, "threshold", err, 1)
    if thr.shape not in ((0,), (1,)) or np.any(thr < 0):
        raise err(f"threshold must be empty or one number >= 0; got {thr!r}")
    qe = _float_array(z, "qe_history", err, 1)
    source = _json(z, "source", err)
    boundary = _boundary(z, err, w)
    try:  # (SOM checks the source: a cone it describes, a limb axis)
        return SOM(
            weights=w,
            config=config,
            qe_history=qe if qe.size else None,
            threshold=float(thr[0]) if thr.size else None,
            source=source or None,
            boundary=boundary,
        )
    except SOMError as exc:
        raise err(f"invalid source description {source!r}: {exc}") from None


#: How far below 0 a stored weight's ``w`` may lie (float32 rounding of a canonical one).
_CANONICAL_TOL = 1e-6


def _check_weights(w: np.ndarray, err) -> None:
    """Node weights as :func:`load_map` reads them: near the unit sphere and canonical
    (``w >= 0``)."""
    check_node_norms(w, err)
    if np.any(w[:, 0] < -_CANONICAL_TOL):
        i = int(np.argmin(w[:, 0]))
        raise err(
            f"weights must be canonical quaternions (w >= 0), as the orientations a map "
            f"learns and judges are; node {i} has w = {w[i, 0]:.3g} (a map of negated "
            "weights would judge every orientation outside)"
        )


# Bounds on a stored boundary's parameters (som.boundary's): a margin wider than
# MAX_MARGIN_DEG is no boundary of the data, and a patch larger than MAX_PATCH no patch.


def _params_ok(margin: float, patch: float) -> bool:
    """A stored boundary's margin (degrees) and patch within those bounds, the patch
    whole: what :func:`load_map` reads and :func:`save_map` writes."""
    return 0.0 <= margin <= MAX_MARGIN_DEG and 4 <= patch <= MAX_PATCH and patch.is_integer()


def _boundary(z, err, weights: np.ndarray) -> Boundary | None:
    """The optional learned boundary, or None where the file has none. It must belong to
    ``weights``: one piece per node, centred on that node's direction, with unit facets,
    a reach and chord of real angles above 0 and below 90 deg, most pieces holding their
    own node, and parameters within bounds; its optional core (``boundary_core``) the
    same, with the table's centres and facet counts."""
    if "boundary" not in z:
        if "boundary_core" in z:
            raise err("boundary_core without boundary")
        return None
    table = _piece_table(z, "boundary", err, weights)
    if "boundary_params" not in z:
        raise err("boundary without boundary_params")
    prm = _float_array(z, "boundary_params", err, 1)
    if prm.shape != (2,):
        raise err(f"boundary_params must hold 2 numbers; got shape {prm.shape}")
    margin, patch = float(prm[0]), float(prm[1])
    if not _params_ok(margin, patch):
        raise err(
            f"boundary_params (margin {margin:g} deg, patch {patch:g}) must have a margin in "
            f"[0, {MAX_MARGIN_DEG:g}] deg and a whole patch in [4, {MAX_PATCH}]"
        )
    core = None
    if "boundary_core" in z:
        core = _piece_table(z, "boundary_core", err, weights)
        if not np.array_equal(core[:, T_NF], table[:, T_NF]):
            raise err("boundary_core does not match boundary (its pieces' facet counts differ)")
        if np.any(core[:, T_REACH] < table[:, T_REACH] - 1e-12):
            # a core keeps a share of the margin, so its balls are no wider than the
            # table's: one wider would put corrections onto poses the map rejects
            raise err("boundary_core reaches beyond boundary (a core lies inside its boundary)")
    try:
        return Boundary(table, margin_deg=margin, patch=int(patch), core=core)
    except ValueError as exc:
        raise err(f"invalid boundary: {exc}") from None


def _piece_table(z, key: str, err, weights: np.ndarray) -> np.ndarray:
    """The piece table stored under ``key``, padded to ``ROW`` columns, checked as
    :func:`_boundary` says."""
    k = len(weights)
    t = _float_array(z, key, err, 2)
    if t.shape[0] != k or not T_PLANES <= t.shape[1] <= ROW or (t.shape[1] - T_PLANES) % 4:
        raise err(f"{key} has shape {t.shape}; expected ({k}, {T_PLANES} + 4 n) up to {ROW}")
    table = np.zeros((k, ROW))
    table[:, : t.shape[1]] = t
    nf = t[:, T_NF]  # (whole numbers up to FMAX: table_problem, below)
    if np.any(T_PLANES + 4 * nf > t.shape[1]):
        raise err(f"{key} facet counts exceed the stored facets")
    units = weights / np.linalg.norm(weights, axis=1, keepdims=True)
    if np.any(np.sum(t[:, T_CENTRE : T_CENTRE + 4] * units, axis=1) < 1.0 - 1e-9):
        raise err(f"{key} does not belong to these weights (its pieces' centres differ)")
    problem = table_problem(table)
    if problem is not None:
        raise err(f"{key}: {problem}")
    planes = table[:, T_PLANES:].reshape(k, -1, 4)
    used = np.arange(planes.shape[1])[None, :] < nf[:, None]
    # a fitted piece mostly holds its own node (the patch's samples surround it; on a
    # small map trained on a recording, some do not); where none does, the table holds
    # nothing of its data and the correction's last resort (the nearest node that its
    # piece holds) has nowhere to go
    c = table[:, T_CENTRE : T_CENTRE + 4]
    own = np.einsum("kfi,ki->kf", planes, c) <= 1e-9
    holds = (np.sum(c * c, axis=1) >= table[:, T_REACH] - 1e-12) & np.all(own | ~used, axis=1)
    if not holds.any():
        raise err(f"{key} pieces hold none of their {k} nodes; a fitted boundary holds most")
    return table


DEFAULT_MAP_NAME = "default_map.npz"


def models_dir() -> Path:
    """Folder of the shipped models: inside the installed package, or the repository's
    ``models/`` when running from a checkout."""
    here = Path(__file__).resolve().parents[1]  # the jointlimit package
    for candidate in (here / "models", here.parent / "models"):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"no models folder beside {here}; is the installation complete?")


def default_map_path() -> Path:
    """Path of the shipped default map (45 degree cone, Table I settings)."""
    return models_dir() / DEFAULT_MAP_NAME
