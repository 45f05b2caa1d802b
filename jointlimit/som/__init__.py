"""The self-organising map: training, its answer, the limiter, saved maps, fit, evaluate.

The names of the training modules (``network``, ``maps``, ``fit``: they load JAX) are
imported on first use (PEP 562), so that the limiter and the map's answer, which a
simulation's per-step path uses, do not load JAX.
"""

from ..lazy import lazy_names
from .datasets import TestSet as TestSet
from .datasets import test_set as test_set
from .datasets import training_swings as training_swings
from .evaluate import evaluate as evaluate
from .limiter import SOM_MODES as SOM_MODES
from .limiter import Limiter as Limiter
from .limiter import SOMLimiter as SOMLimiter
from .limiter import calibrate_threshold as calibrate_threshold
from .output import OutputSpec as OutputSpec

_LAZY = {
    "fit_cone_map": ".fit",
    "Boundary": ".boundary",
    "BoundaryError": ".boundary",
    "calibrate_margin": ".boundary",
    "fit_boundary": ".boundary",
    "train_sharded": ".sharded",
    "MapFileError": ".maps",
    "default_map_path": ".maps",
    "load_map": ".maps",
    "save_map": ".maps",
    "SOM": ".network",
    "SOMConfig": ".network",
    "quantization_error": ".network",
    "topographic_error": ".network",
    "train": ".network",
    "train_many": ".network",
}

__all__ = [
    "TestSet",
    "test_set",
    "training_swings",
    "evaluate",
    "fit_cone_map",
    "SOM_MODES",
    "Limiter",
    "SOMLimiter",
    "calibrate_threshold",
    "MapFileError",
    "default_map_path",
    "load_map",
    "save_map",
    "SOM",
    "SOMConfig",
    "quantization_error",
    "topographic_error",
    "train",
    "train_many",
    "train_sharded",
    "Boundary",
    "BoundaryError",
    "calibrate_margin",
    "fit_boundary",
    "OutputSpec",
]


__getattr__, __dir__ = lazy_names(__name__, _LAZY, __all__)
del lazy_names
