"""The one video writer: RGB frames to a GIF or an MP4 file, the format chosen by the file name.

    write_video("episode.mp4", frames, fps=24)    # H.264 (libx264, yuv420p) through imageio's PyAV plugin
    write_video("episode.gif", frames, fps=24)    # looping GIF through imageio's Pillow plugin

Every command that records a video (``python -m ma2cl.collect.drones.video``, ``python -m
ma2cl.collect.mamujoco.video``, ``ma2cl eval --video``) writes through it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ma2cl.core.errors import UserError

VIDEO_SUFFIXES = (".gif", ".mp4")
"""File name endings ``write_video`` knows (case-insensitive)."""
MP4_CODEC = "libx264"
"""H.264: plays in browsers and every common player."""


def check_video_path(path: Path | str, flag: str) -> Path:
    """``path`` as a Path if it ends in .gif or .mp4, else a UserError naming ``flag`` (e.g. "--out");
    callers check before rendering an episode."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise UserError(f"{flag} {path}: expected a file name ending in .gif or .mp4 (the video format)")
    return path


def write_video(path: Path | str, frames: Sequence[np.ndarray], fps: float) -> Path:
    """Write ``frames`` (each [H, W, 3] uint8 RGB, all the same size) to ``path`` at ``fps``
    frames per second; returns the path (parent folders are created).

    MP4 needs even sizes (yuv420p): an odd last row or column is dropped. A GIF stores a run of
    identical frames once with their summed duration (Pillow's encoder), so playback time is
    kept but a reader may count fewer frames."""
    path = check_video_path(path, "video file")
    if len(frames) == 0:
        raise UserError(f"{path}: no frames to write")
    if not fps > 0:
        raise UserError(f"{path}: frame rate {fps}: expected > 0")
    video = np.stack([np.asarray(f, dtype=np.uint8)[..., :3] for f in frames])  # [T, H, W, 3]
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, video, plugin="pillow", extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        height, width = video.shape[1] // 2 * 2, video.shape[2] // 2 * 2
        iio.imwrite(
            path,
            np.ascontiguousarray(video[:, :height, :width]),
            plugin="pyav",
            extension=".mp4",
            codec=MP4_CODEC,
            fps=fps,
        )
    return path
