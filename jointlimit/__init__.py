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
from .poses import PoseFileError as PoseFileError
from .poses import PoseReport as PoseReport
from .poses import PoseSeries as PoseSeries
from .poses import assess as assess
from .poses import fit_recorded_map as fit_recorded_map
from .poses import load_poses as load_poses
from .runtime import JointLimit as JointLimit
from .runtime import JointLimitError as JointLimitError
from .runtime import JointLimits as JointLimits
from .runtime import ball_joints as ball_joints
from .runtime import compiling as compiling
from .som import SOM as SOM
from .som import Limiter as Limiter
from .som import MapFileError as MapFileError
from .som import OutputSpec as OutputSpec
from .som import SOMConfig as SOMConfig
from .som import SOMLimiter as SOMLimiter
from .som import TestSet as TestSet
from .som import calibrate_threshold as calibrate_threshold
from .som import default_map_path as default_map_path
from .som import evaluate as evaluate
from .som import fit_cone_map as fit_cone_map
from .som import load_map as load_map
from .som import quantization_error as quantization_error
from .som import save_map as save_map
from .som import test_set as test_set
from .som import topographic_error as topographic_error
from .som import train as train
from .som import train_many as train_many
from .som import training_swings as training_swings
from .version import __version__ as __version__

__all__ = [
    "__version__",
    "Error",
    "SimulationFailure",
    "quaternion",
    "SwingCone",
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
