"""Anatomically plausible ball-joint limits for MuJoCo, learned with interpolated SOMs.

The public names are re-exported here; each lives in the module of its concept:
``quaternion`` (geometry), ``cone`` (the analytic swing cone), ``datasets``, ``som``
(training), ``output`` (the map's answer), ``limiter``, ``maps`` (saved maps),
``evaluate`` and ``fit``.
"""

__version__ = "0.1.0"

from . import quaternion as quaternion
from .cone import SwingCone as SwingCone
from .datasets import TestSet as TestSet
from .datasets import test_set as test_set
from .datasets import training_swings as training_swings
from .evaluate import evaluate as evaluate
from .fit import fit_cone_map as fit_cone_map
from .limiter import Limiter as Limiter
from .limiter import SOMLimiter as SOMLimiter
from .limiter import calibrate_threshold as calibrate_threshold
from .maps import MapFileError as MapFileError
from .maps import default_map_path as default_map_path
from .maps import load_map as load_map
from .maps import save_map as save_map
from .output import OutputSpec as OutputSpec
from .som import SOM as SOM
from .som import SOMConfig as SOMConfig
from .som import quantization_error as quantization_error
from .som import topographic_error as topographic_error
from .som import train as train
from .som import train_many as train_many

__all__ = [
    "__version__",
    "quaternion",
    "SwingCone",
    "TestSet",
    "test_set",
    "training_swings",
    "evaluate",
    "fit_cone_map",
    "Limiter",
    "SOMLimiter",
    "calibrate_threshold",
    "MapFileError",
    "default_map_path",
    "load_map",
    "save_map",
    "OutputSpec",
    "SOM",
    "SOMConfig",
    "quantization_error",
    "topographic_error",
    "train",
    "train_many",
]
