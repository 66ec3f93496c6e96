"""Data: LeRobot v3.0 datasets (read and write), normalization stats, chunked training
samples, and `tacvla collect` (scripted demonstrations from the simulator)."""
