"""Rig calibration from ChArUco board views: detection, intrinsics, spanning-tree extrinsics, bundle adjustment."""


class CalibrationInputError(ValueError):
    """Input that cannot be calibrated from; the message names the file, camera or flag and the problem."""
