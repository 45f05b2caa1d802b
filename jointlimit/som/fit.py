"""From a cone to a ready map: data, training, threshold and boundary calibration, description."""

from __future__ import annotations

from collections.abc import Callable

from ..geometry.cone import SwingCone
from .boundary import fit_boundary
from .datasets import training_swings
from .limiter import calibrate_threshold
from .network import SOM, SOMConfig, train

__all__ = ["fit_cone_map"]


def fit_cone_map(
    cone: SwingCone | None = None,
    *,
    patterns: int = 1000,
    config: SOMConfig | None = None,
    data_seed: int | None = None,
    threshold_quantile: float = 1.0,
    patch: int = 64,
    margin_deg: float = 0.3,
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
        progress: optional ``callback(epochs_done, epochs_total)``.
    """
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
    return som.replace(
        threshold=calibrate_threshold(som, data, threshold_quantile),
        source=source,
        # a handful of patterns gives patches of all of them (fewer than 8: no boundary)
        boundary=(
            fit_boundary(som.weights, data, patch=min(patch, patterns), margin_deg=margin_deg)
            if patterns >= 8
            else None
        ),
    )
