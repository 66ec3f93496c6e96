"""Episode videos a person can read: the cameras side by side, what the pad felt as a
heatmap, and a timeline of the contact flag under them. Written as H.264 mp4 with PyAV."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

PANEL_HEIGHT = 240
TIMELINE_HEIGHT = 16
TACTILE_MAX = 60.0  # counts mapped to the top of the colour scale


def _nearest_resize(image: np.ndarray, height: int) -> np.ndarray:
    """Scale an (h, w, 3) image to `height` rows by nearest neighbour (keeps the aspect)."""
    h, w = image.shape[:2]
    width = max(1, round(w * height / h))
    rows = np.arange(height) * h // height
    cols = np.arange(width) * w // width
    return image[rows][:, cols]


def tactile_heatmap(tactile: np.ndarray, height: int = PANEL_HEIGHT) -> np.ndarray:
    """A (15, 8) map in counts as an RGB image (height, ~height * 8 / 15, 3) uint8."""
    from matplotlib import colormaps

    scaled = np.clip(np.asarray(tactile, dtype=np.float32) / TACTILE_MAX, 0.0, 1.0)
    rgb = (colormaps["inferno"](scaled)[..., :3] * 255).astype(np.uint8)  # (15, 8, 3)
    return _nearest_resize(rgb, height)


def contact_timeline(contact: Sequence[bool] | np.ndarray, step: int, width: int) -> np.ndarray:
    """(TIMELINE_HEIGHT, width, 3): green where the contact flag is on, a white cursor at
    `step`."""
    flags = np.asarray(contact, dtype=bool)
    columns = np.minimum(np.arange(width) * len(flags) // width, len(flags) - 1)
    strip = np.full((TIMELINE_HEIGHT, width, 3), 40, dtype=np.uint8)
    strip[:, flags[columns]] = (40, 200, 80)
    strip[:, columns == step] = 255
    return strip


def compose_frame(
    cameras: Sequence[np.ndarray],
    tactile: np.ndarray,
    contact: Sequence[bool] | np.ndarray,
    step: int,
) -> np.ndarray:
    """One video frame: cameras and heatmap side by side over the contact timeline."""
    panels = [_nearest_resize(image, PANEL_HEIGHT) for image in cameras]
    panels.append(tactile_heatmap(tactile))
    top = np.concatenate(panels, axis=1)
    frame = np.concatenate([top, contact_timeline(contact, step, top.shape[1])], axis=0)
    # H.264 with yuv420p needs even sides
    return frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]


def render_episode_video(
    frames: Sequence[np.ndarray | Sequence[np.ndarray]],
    tactile: Sequence[np.ndarray] | np.ndarray,
    contact: Sequence[bool] | np.ndarray,
    path: str | Path,
    fps: int = 10,
) -> Path:
    """Write an episode video to `path` (mp4).

    frames: per step, one (H, W, 3) uint8 image or a sequence of them (e.g. front, wrist);
    tactile: (T, 15, 8) counts; contact: (T,) bool (the contact flag a policy saw).
    """
    if not (len(frames) == len(tactile) == len(contact)) or len(frames) == 0:
        raise ValueError(
            "render_episode_video: expected equal, non-zero lengths, got "
            f"frames={len(frames)}, tactile={len(tactile)}, contact={len(contact)}"
        )
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = None
        for step, (cams, tac) in enumerate(zip(frames, tactile, strict=True)):
            cameras = [cams] if isinstance(cams, np.ndarray) else list(cams)
            image = compose_frame(cameras, tac, contact, step)
            if stream is None:
                stream = container.add_stream("libx264", rate=fps)
                stream.height, stream.width = image.shape[:2]
                stream.pix_fmt = "yuv420p"
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        assert stream is not None  # frames is non-empty
        for packet in stream.encode():
            container.mux(packet)
    return path
