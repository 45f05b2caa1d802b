"""From a cone to a ready map: data, training, threshold and boundary calibration, description."""

from __future__ import annotations

import numbers
from collections.abc import Callable

import numpy as np

from ..geometry.cone import SwingCone
from .boundary import MAX_PATCH, BoundaryError, checked_margin, fit_boundary
from .datasets import training_swings
from .limiter import calibrate_threshold
from .network import SOM, SOMConfig, SOMError, SOMTypeError, train

__all__ = ["MIN_BOUNDARY_SAMPLES", "fit_cone_map"]

#: The fewest swings a boundary of its own is fitted to (``boundary_samples``): the
#: default patch. Fewer (8 gave patches of 4) left pieces so thin that corrections landed
#: where the map still rejects them.
MIN_BOUNDARY_SAMPLES = 64


def fit_cone_map(
    cone: SwingCone | None = None,
    *,
    patterns: int = 1000,
    config: SOMConfig | None = None,
    data_seed: int | None = None,
    threshold_quantile: float = 1.0,
    patch: int = 64,
    margin_deg: float = 0.3,
    boundary_samples: int | None = None,
    boundary_patch: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SOM:
    """Train a map on ``patterns`` seeded swings of ``cone`` and calibrate its threshold.

    Args:
        cone: the valid set (default: 45 degree half-angle, twist zero).
        patterns: number of training swings (Table I: 1000).
        config: SOM settings (Table I defaults).
        data_seed: seed of the training swings (default: the config's seed).
        threshold_quantile: quantile of training distances used as validity threshold.
        patch, margin_deg: the learned boundary's patch size and outward margin
            (:func:`~jointlimit.som.boundary.fit_boundary`).
        boundary_samples: fit the learned boundary to this many swings of the cone (at
            least :data:`MIN_BOUNDARY_SAMPLES`; the same seed) instead of the training
            swings, with patches of ``patch * boundary_samples / patterns`` samples (as
            wide as on the training swings); the weights and threshold are unchanged.
            Denser samples put the hull's chords nearer the rim, so that a margin near 0
            keeps the boundary inside it.
        boundary_patch: with ``boundary_samples``, the patch in those samples instead of
            the scaled ``patch`` (4 up to all of them). The shipped map's pieces hold 480
            of its 20000: a limb sliding along the rim moves more smoothly on narrower
            pieces, and a correction searches fewer of them (see the README).
        progress: optional ``callback(epochs_done, epochs_total)``.
    """
    if isinstance(patterns, bool) or not isinstance(patterns, int | np.integer) or patterns < 8:
        # one swing gives a threshold of 0 and no boundary: a map that rejects its own answers
        raise SOMError(f"patterns must be an integer >= 8; got {patterns!r}")
    _check_before_training(cone, config, data_seed, threshold_quantile, patch, margin_deg)
    bpatch = _boundary_patch(patch, patterns, boundary_samples, boundary_patch)
    cone = SwingCone() if cone is None else cone
    config = SOMConfig() if config is None else config
    seed = config.seed if data_seed is None else data_seed
    data = training_swings(cone, patterns, seed=seed)
    som = train(data, config, progress=progress)
    source = {
        "kind": "cone",
        "half_angle_deg": cone.half_angle_deg,
        "axis": list(cone.axis),
        "twist": cone.twist,
        "patterns": patterns,
        "data_seed": seed,
        "threshold_quantile": threshold_quantile,
    }
    if boundary_samples is None:
        bdata = data
    else:
        bdata = training_swings(cone, int(boundary_samples), seed=seed)
        source["boundary_samples"] = int(boundary_samples)
    return som.replace(
        threshold=calibrate_threshold(som, data, threshold_quantile),
        source=source,
        boundary=(
            fit_boundary(som.weights, bdata, patch=bpatch, margin_deg=margin_deg)
            if len(bdata) >= 8
            else None
        ),
    )


def _boundary_patch(patch: int, patterns: int, boundary_samples, boundary_patch=None) -> int:
    """The patch the boundary is fitted with, ``boundary_samples`` and ``boundary_patch``
    checked: a handful of patterns gives patches of all of them (fewer than 8: no
    boundary); boundary samples of their own give patches as wide as ``patch`` is on the
    patterns, or ``boundary_patch`` of them where it is given. Called before the
    training, so that neither a bad ``boundary_samples`` nor a patch past
    :data:`~jointlimit.som.boundary.MAX_PATCH` fails only once the map is trained."""
    if boundary_patch is not None and boundary_samples is None:
        raise SOMError(
            "boundary_patch needs boundary_samples (the training swings' boundary takes "
            "its patch from patch)"
        )
    if boundary_samples is None:
        bpatch = min(patch, patterns)
    else:
        if (
            isinstance(boundary_samples, bool)
            or not isinstance(boundary_samples, int | np.integer)
            or boundary_samples < MIN_BOUNDARY_SAMPLES
        ):
            raise SOMError(
                f"boundary_samples must be an integer >= {MIN_BOUNDARY_SAMPLES}; "
                f"got {boundary_samples!r}"
            )
        n = int(boundary_samples)
        if boundary_patch is None:
            bpatch = min(max(4, round(patch * n / patterns)), n)
        elif (
            isinstance(boundary_patch, bool)
            or not isinstance(boundary_patch, int | np.integer)
            or not 4 <= boundary_patch <= n
        ):
            raise SOMError(
                f"boundary_patch must be an integer from 4 to boundary_samples ({n}); "
                f"got {boundary_patch!r}"
            )
        else:
            bpatch = int(boundary_patch)
    if bpatch > MAX_PATCH:
        raise SOMError(
            f"the boundary's patch would hold {bpatch} samples (patch={patch!r}"
            + ("" if boundary_samples is None else f" scaled by {boundary_samples} / {patterns}")
            + f"), more than the {MAX_PATCH} a boundary keeps: give a smaller patch"
        )
    return int(bpatch)


def _check_before_training(cone, config, data_seed, threshold_quantile, patch, margin_deg):
    """The arguments of :func:`fit_cone_map` that its calibration and boundary read after
    the training, checked before it (so that none fails only once the map is trained)."""
    if cone is not None and not isinstance(cone, SwingCone):
        raise SOMTypeError(f"cone must be a SwingCone or None; got {type(cone).__name__}")
    if config is not None and not isinstance(config, SOMConfig):
        raise SOMTypeError(f"config must be a SOMConfig or None; got {type(config).__name__}")
    if data_seed is not None and (
        isinstance(data_seed, bool) or not isinstance(data_seed, int | np.integer) or data_seed < 0
    ):
        raise SOMError(f"data_seed must be an integer >= 0 or None; got {data_seed!r}")
    if data_seed is None and config is not None and config.seed < 0:
        # the swings' seed defaults to the map's, and NumPy's generators take none below 0
        raise SOMError(
            f"the training swings' seed defaults to config.seed ({config.seed}), which must "
            "then be >= 0; pass data_seed >= 0 to keep a negative map seed"
        )

    def number(v) -> bool:
        return not isinstance(v, bool | np.bool_) and isinstance(v, numbers.Real)

    if not number(threshold_quantile) or not 0.0 < threshold_quantile <= 1.0:
        raise SOMError(f"threshold_quantile must be a number in (0, 1]; got {threshold_quantile!r}")
    if isinstance(patch, bool) or not isinstance(patch, int | np.integer) or patch < 4:
        raise SOMError(f"patch must be an integer >= 4; got {patch!r}")
    try:  # the boundary's own rule, raised as the fit's error
        checked_margin(margin_deg)
    except BoundaryError as exc:
        raise SOMError(str(exc)) from None
