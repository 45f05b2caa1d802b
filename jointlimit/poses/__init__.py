"""Recorded poses: reading recordings (BVH, CSV, NPY, qpos logs) and judging each pose."""

from .assess import PoseReport as PoseReport
from .assess import assess as assess
from .learn import fit_recorded_map as fit_recorded_map
from .recordings import PoseFileError as PoseFileError
from .recordings import PoseSeries as PoseSeries
from .recordings import load_poses as load_poses

__all__ = ["PoseReport", "assess", "fit_recorded_map", "PoseFileError", "PoseSeries", "load_poses"]
