"""The cross-arm: 2D detection of the arm and its bolt holes, and its 3D geometry (NumPy + OpenCV only).

Frames and units as in INTERFACE.md: metres in the left camera frame, pixels of the original images.
"""
from polenet.crossarm.detect import Arm2D, find_arm_2d, find_holes
from polenet.crossarm.geometry import (
    arm_angle_range,
    arm_angle_range_at,
    CrossarmMeasurement,
    epipolar_epsilon,
    epipolar_residuals,
    face_model_holes,
    fit_line_3d,
    fit_plane_through_line,
    match_holes,
    measure_crossarm,
)

__all__ = [
    "Arm2D", "arm_angle_range", "arm_angle_range_at", "face_model_holes", "CrossarmMeasurement", "epipolar_epsilon", "epipolar_residuals", "find_arm_2d", "find_holes",
    "fit_line_3d", "fit_plane_through_line", "match_holes", "measure_crossarm",
]
