"""Anatomically plausible joint limits for MuJoCo, learned with interpolated SOMs.

The public names are re-exported here; each lives in the subpackage of its layer:

* :mod:`jointlimit.geometry`: quaternions, the analytic swing cone, joint frames;
* :mod:`jointlimit.som`: training, the map's answer, the limiter, saved maps, fit, evaluate;
* :mod:`jointlimit.runtime`: limits attached to a MuJoCo model (explicit, batch, callbacks);
* :mod:`jointlimit.poses`: recorded poses, their assessment, maps learned from them;
* :mod:`jointlimit.experiments`: the scenarios and comparisons the command line runs.
"""

from .lazy import lazy_names
from .version import __version__ as __version__

# Every public name is imported on first use (PEP 562), so that ``import jointlimit``
# loads nothing but this file (no NumPy, MuJoCo or JAX): the command line's signal
# handlers are then in place before any costly import, and a simulation's per-step path
# (``jointlimit.runtime``, the limiter) never loads JAX.
_LAZY = {
    "Error": ".errors",
    "SimulationFailure": ".errors",
    "quaternion": ".geometry",
    "SwingCone": ".geometry",
    "SwingTwistLimit": ".geometry",
    "fit_swingtwist": ".geometry",
    "fit_cone": ".geometry",
    "HingeChain": ".geometry",
    "CompositeJointError": ".runtime",
    "find_shoulders": ".runtime",
    "Boundary": ".som",
    "BoundaryError": ".som",
    "calibrate_margin": ".som",
    "fit_boundary": ".som",
    "train_sharded": ".som",
    "JointLimit": ".runtime",
    "JointLimitError": ".runtime",
    "JointLimits": ".runtime",
    "ball_joints": ".runtime",
    "compiling": ".runtime",
    "Limiter": ".som",
    "OutputSpec": ".som",
    "SOMLimiter": ".som",
    "TestSet": ".som",
    "calibrate_threshold": ".som",
    "evaluate": ".som",
    "test_set": ".som",
    "training_swings": ".som",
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
    "fit_cone",
    "HingeChain",
    "CompositeJointError",
    "find_shoulders",
    "Boundary",
    "BoundaryError",
    "calibrate_margin",
    "fit_boundary",
    "train_sharded",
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
