"""The self-organising map: training, its answer, the limiter, saved maps, fit, evaluate."""

from .datasets import TestSet as TestSet
from .datasets import test_set as test_set
from .datasets import training_swings as training_swings
from .evaluate import evaluate as evaluate
from .fit import fit_cone_map as fit_cone_map
from .limiter import SOM_MODES as SOM_MODES
from .limiter import Limiter as Limiter
from .limiter import SOMLimiter as SOMLimiter
from .limiter import calibrate_threshold as calibrate_threshold
from .maps import MapFileError as MapFileError
from .maps import default_map_path as default_map_path
from .maps import load_map as load_map
from .maps import save_map as save_map
from .network import SOM as SOM
from .network import SOMConfig as SOMConfig
from .network import quantization_error as quantization_error
from .network import topographic_error as topographic_error
from .network import train as train
from .network import train_many as train_many
from .output import OutputSpec as OutputSpec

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
    "OutputSpec",
]
