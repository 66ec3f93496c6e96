"""Tactile hardware: the serial driver for 3D-ViTac-style arrays, calibration, a fake device
and a terminal monitor."""
