"""Headless MaMuJoCo frames (MUJOCO_GL=egl) and episode videos."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from ma2cl.collect.mamujoco.env import RENDER_HEIGHT, RENDER_WIDTH, make  # noqa: E402
from ma2cl.collect.mamujoco.video import main, record_episode  # noqa: E402
from ma2cl.collect.registry import EnvConfig  # noqa: E402
from ma2cl.core.errors import UserError  # noqa: E402
from ma2cl.core.video import write_video  # noqa: E402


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
    import imageio.v3 as iio

    mp4 = iio.imread(write_video(tmp_path / "ep.mp4", frames, fps=20), plugin="pyav", index=None)
    assert mp4.shape == (7, RENDER_HEIGHT, RENDER_WIDTH, 3)
    gif = iio.imread(write_video(tmp_path / "ep.gif", frames, fps=20), index=None)
    assert gif.shape == (7, RENDER_HEIGHT, RENDER_WIDTH, 3)


def test_video_command_line(cheetah, tmp_path):
    out = main(["mamujoco/Swimmer-2x1", "--out", str(tmp_path / "s.gif"), "--steps", "3", "--zero-actions"])
    assert out.exists() and out.stat().st_size > 0
    with pytest.raises(UserError, match="--out .*s.avi: expected a file name ending in .gif or .mp4"):
        main(["mamujoco/Swimmer-2x1", "--out", str(tmp_path / "s.avi"), "--steps", "3"])
    assert not (tmp_path / "s.avi").exists()
