"""Calibration files: camera intrinsics, hand-eye, plate geometry."""
