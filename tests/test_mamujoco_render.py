"""Headless MaMuJoCo frames (MUJOCO_GL=egl) and episode videos."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from ma2cl.collect.mamujoco.env import RENDER_HEIGHT, RENDER_WIDTH, make  # noqa: E402
from ma2cl.collect.mamujoco.video import main, record_episode, write_video  # noqa: E402
from ma2cl.collect.registry import EnvConfig  # noqa: E402
from ma2cl.core.errors import UserError  # noqa: E402


@pytest.fixture(scope="module")
def cheetah():
    env = make(EnvConfig(env="mamujoco/HalfCheetah-2x3"))
    env.reset(seed=0)
    try:
        env.render()
    except Exception as e:  # no EGL device or library on this machine
        pytest.skip(f"headless MuJoCo rendering (MUJOCO_GL={os.environ.get('MUJOCO_GL')}) is unavailable: {e}")
    yield env
    env.close()


def test_render_returns_an_rgb_frame_that_follows_the_state(cheetah):
    cheetah.reset(seed=0)
    first = cheetah.render()
    assert first.shape == (RENDER_HEIGHT, RENDER_WIDTH, 3) and first.dtype == np.uint8
    assert first.std() > 5  # not a blank image
    for _ in range(15):
        cheetah.step(np.ones((2, 3), np.float32))
    assert np.abs(cheetah.render().astype(int) - first.astype(int)).mean() > 1.0


def test_episode_videos_are_written_as_mp4_and_gif(cheetah, tmp_path):
    frames, ret = record_episode(cheetah, seed=1, steps=6)
    assert len(frames) == 7 and np.isfinite(ret)
    import cv2
    from PIL import Image

    mp4 = write_video(frames, tmp_path / "ep.mp4", fps=20)
    cap = cv2.VideoCapture(str(mp4))
    n, (ok, frame) = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), cap.read()
    cap.release()
    assert n == 7 and ok and frame.shape == (RENDER_HEIGHT, RENDER_WIDTH, 3)
    gif = write_video(frames, tmp_path / "ep.gif", fps=20)
    assert Image.open(gif).n_frames == 7
    with pytest.raises(UserError, match=".mp4 or .gif"):
        write_video(frames, tmp_path / "ep.avi", fps=20)


def test_video_command_line(cheetah, tmp_path):
    out = main(["mamujoco/Swimmer-2x1", "--out", str(tmp_path / "s.gif"), "--steps", "3", "--zero-actions"])
    assert out.exists() and out.stat().st_size > 0
