"""Anatomically plausible joint limits for MuJoCo, learned with interpolated SOMs.

The public names are re-exported here; each lives in the subpackage of its layer:

* :mod:`jointlimit.geometry`: quaternions, the analytic swing cone, joint frames;
* :mod:`jointlimit.som`: training, the map's answer, the limiter, saved maps, fit, evaluate;
* :mod:`jointlimit.runtime`: limits attached to a MuJoCo model (explicit, batch, callbacks);
* :mod:`jointlimit.poses`: recorded poses, their assessment, maps learned from them;
* :mod:`jointlimit.experiments`: the scenarios and comparisons the command line runs.
"""

from .errors import Error as Error
from .errors import SimulationFailure as SimulationFailure
from .geometry import quaternion as quaternion
from .geometry.cone import SwingCone as SwingCone
from .geometry.swingtwist import SwingTwistLimit as SwingTwistLimit
from .geometry.swingtwist import fit_swingtwist as fit_swingtwist
from .lazy import lazy_names
from .runtime import JointLimit as JointLimit
from .runtime import JointLimitError as JointLimitError
from .runtime import JointLimits as JointLimits
from .runtime import ball_joints as ball_joints
from .runtime import compiling as compiling
from .som import Limiter as Limiter
from .som import OutputSpec as OutputSpec
from .som import SOMLimiter as SOMLimiter
from .som import TestSet as TestSet
from .som import calibrate_threshold as calibrate_threshold
from .som import evaluate as evaluate
from .som import test_set as test_set
from .som import training_swings as training_swings
from .version import __version__ as __version__

# Names whose modules load JAX (training, saved maps, recordings' maps) are imported on
# first use (PEP 562): a simulation's per-step path (``jointlimit.runtime``, the limiter)
# then never loads JAX.
_LAZY = {
    "PoseFileError": ".poses",
    "PoseReport": ".poses",
    "PoseSeries": ".poses",
    "assess": ".poses",
    "fit_recorded_map": ".poses",
    "load_poses": ".poses",
    "SOM": ".som",
    "MapFileError": ".som",
    "SOMConfig": ".som",
    "default_map_path": ".som",
    "fit_cone_map": ".som",
    "load_map": ".som",
    "quantization_error": ".som",
    "save_map": ".som",
    "topographic_error": ".som",
    "train": ".som",
    "train_many": ".som",
}

__all__ = [
    "__version__",
    "Error",
    "SimulationFailure",
    "quaternion",
    "SwingCone",
    "SwingTwistLimit",
    "fit_swingtwist",
    "PoseFileError",
    "PoseReport",
    "PoseSeries",
    "assess",
    "fit_recorded_map",
    "load_poses",
    "JointLimit",
    "JointLimitError",
    "JointLimits",
    "ball_joints",
    "compiling",
    "SOM",
    "Limiter",
    "MapFileError",
    "OutputSpec",
    "SOMConfig",
    "SOMLimiter",
    "TestSet",
    "calibrate_threshold",
    "default_map_path",
    "evaluate",
    "fit_cone_map",
    "load_map",
    "quantization_error",
    "save_map",
    "test_set",
    "topographic_error",
    "train",
    "train_many",
    "training_swings",
]


__getattr__, __dir__ = lazy_names(__name__, _LAZY, __all__)
del lazy_names
