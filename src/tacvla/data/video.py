"""MP4 encoding and decoding of camera streams with PyAV, the way LeRobot v3 stores them.

LeRobot's recorder encodes with SVT-AV1 (`libsvtav1`, yuv420p, GOP 2, CRF 30, preset 12)
and decodes with dav1d; PyAV's wheels ship both, so the same defaults are ours. The codec is
lossy: a decoded frame differs from the recorded one by a few intensity levels.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, cast

import av
import numpy as np

from tacvla.threads import cpu_budget

# SVT-AV1 prints its whole configuration to stderr for every file unless told otherwise
# (1 = errors only). A user's explicit setting wins.
os.environ.setdefault("SVT_LOG", "1")


@dataclass(frozen=True)
class VideoEncoding:
    """Encoder settings; recorded in `info.json` as LeRobot does (`video.g`, `video.crf`, ...)."""

    vcodec: str = "libsvtav1"
    pix_fmt: str = "yuv420p"
    g: int = 2  # keyframe every 2 frames: random access stays cheap (LeRobot's default)
    crf: int = 30
    preset: int | None = 12  # SVT-AV1 speed preset; ignored by codecs without one

    def codec_options(self) -> dict[str, str]:
        options = {"g": str(self.g), "crf": str(self.crf)}
        if self.preset is not None and self.vcodec == "libsvtav1":
            options["preset"] = str(self.preset)
        return options


# Exact frames: H.264 in RGB at CRF 0 (lossless), about 5x the bytes of the AV1 default at
# 96 px (4.5x for T1's 50 demonstrations). LeRobot's AV1 keeps colour at half resolution
# (yuv420p), which at 96 px blurs an object's edges: a policy trained on decoded frames then
# meets other images in the simulator, whose frames are never encoded (`tacvla collect
# --lossless-video`; `benchmarks/diagnosis_probes.py --probes localization_rollout`).
LOSSLESS_VIDEO = VideoEncoding(vcodec="libx264rgb", pix_fmt="rgb24", crf=0, preset=None)


def encode_video(
    frames: np.ndarray, path: Path, fps: int, encoding: VideoEncoding = VideoEncoding()
) -> None:
    """Encode `frames` (T, H, W, 3) uint8 RGB into an mp4 at `path`, one frame per 1/fps s."""
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(
            f"encode_video expects (T, H, W, 3) uint8 frames, got {frames.shape} {frames.dtype}"
        )
    _, height, width, _ = frames.shape
    with av.open(str(path), "w", format="mp4") as container:
        stream = cast(
            av.VideoStream,
            container.add_stream(encoding.vcodec, fps, options=encoding.codec_options()),
        )
        stream.pix_fmt = encoding.pix_fmt
        stream.width, stream.height = width, height
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())  # flush the encoder's delayed frames


def decode_video(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """All frames of an mp4: ((N, H, W, 3) uint8 RGB, (N,) float64 timestamps in seconds)."""
    frames, timestamps = [], []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        # FFmpeg's default is a thread per core; in a data-loading worker that is one
        # thread too many per worker (`tacvla.threads`).
        stream.codec_context.thread_count = cpu_budget()
        time_base = _time_base(stream)
        for frame in container.decode(stream):
            if frame.pts is None:
                raise ValueError(f"{path}: a frame without a presentation timestamp")
            frames.append(frame.to_ndarray(format="rgb24"))
            timestamps.append(float(frame.pts * time_base))
    if not frames:
        raise ValueError(f"{path} holds no video frames")
    return np.stack(frames), np.asarray(timestamps)


def _time_base(stream: av.VideoStream) -> Fraction:
    if stream.time_base is None:
        raise ValueError("video stream without a time base")
    return stream.time_base


def video_duration(path: Path) -> float:
    """Duration of the first video stream in seconds (what LeRobot stores as `to_timestamp`)."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if stream.duration is not None:
            return float(stream.duration * _time_base(stream))
        if container.duration is None:
            raise ValueError(f"{path}: neither the stream nor the container has a duration")
        return float(container.duration / av.time_base)


def video_info(path: Path, encoding: VideoEncoding) -> dict[str, Any]:
    """The `info` block LeRobot writes for a video feature in `meta/info.json`."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info: dict[str, Any] = {
            "video.height": stream.height,
            "video.width": stream.width,
            "video.codec": stream.codec_context.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt,
            "video.fps": int(stream.base_rate or 0),
            "video.channels": 3,
            "has_audio": bool(container.streams.audio),
        }
    for name, value in asdict(encoding).items():
        if name != "vcodec":  # the stream's own codec name is recorded above
            info.setdefault(f"video.{name}", value)
    info["is_depth_map"] = False
    return info
