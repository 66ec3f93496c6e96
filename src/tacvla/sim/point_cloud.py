"""Point clouds for the DP3 baseline: front-camera depth -> world points -> workspace crop ->
farthest point sampling to a fixed count."""

from __future__ import annotations

import mujoco
import numpy as np

NUM_POINTS = 512
# Workspace crop in the world frame (m): the table area in front of the robot, above the top.
WORKSPACE_LOW = np.array([0.2, -0.4, 0.003])
WORKSPACE_HIGH = np.array([0.9, 0.45, 0.5])


def depth_to_points(
    depth: np.ndarray, model: mujoco.MjModel, data: mujoco.MjData, camera: str
) -> np.ndarray:
    """Back-project a depth image (H, W) in metres from `camera` to world points (H*W, 3)."""
    height, width = depth.shape
    cam = model.camera(camera).id
    fovy = np.deg2rad(model.cam_fovy[cam])
    focal = 0.5 * height / np.tan(fovy / 2)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    # camera frame: x right, y up, looking along -z
    x = (u - width / 2) / focal * depth
    y = -(v - height / 2) / focal * depth
    points_cam = np.stack([x, y, -depth], axis=-1).reshape(-1, 3)  # (H*W, 3)
    rot = data.cam_xmat[cam].reshape(3, 3)
    return points_cam @ rot.T + data.cam_xpos[cam]


def farthest_point_sample(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` points (count, 3) spread over `points` (N, 3); pads by repetition if N < count."""
    if len(points) == 0:
        return np.zeros((count, 3), dtype=np.float32)
    if len(points) <= count:
        index = rng.choice(len(points), count - len(points))
        return np.concatenate([points, points[index]]).astype(np.float32)
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = rng.integers(len(points))
    dist = np.full(len(points), np.inf)
    for i in range(1, count):
        dist = np.minimum(dist, np.sum((points - points[chosen[i - 1]]) ** 2, axis=-1))
        chosen[i] = int(np.argmax(dist))
    return points[chosen].astype(np.float32)


def workspace_cloud(world_points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Crop to the workspace and sample NUM_POINTS: float32 (512, 3), world frame."""
    inside = np.all((world_points > WORKSPACE_LOW) & (world_points < WORKSPACE_HIGH), axis=-1)
    points = world_points[inside]
    if len(points) > 4 * NUM_POINTS:  # FPS is O(N * 512): thin the input first
        points = points[rng.choice(len(points), 4 * NUM_POINTS, replace=False)]
    return farthest_point_sample(points, NUM_POINTS, rng)
