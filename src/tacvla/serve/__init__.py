"""Serving TacVLA to robots: the openpi-compatible server, the robot-side client and the
action-chunk broker."""
