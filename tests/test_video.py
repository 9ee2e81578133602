"""The one video writer (ma2cl.core.video): GIF and MP4 round trips read back with imageio."""

import imageio.v3 as iio
import numpy as np
import pytest

from ma2cl.core.errors import UserError
from ma2cl.core.video import write_video


def _frames(count, height, width, channels=3):
    """Distinct frames of a few flat colours (exact in a GIF palette), a block moving per frame."""
    frames = []
    for t in range(count):
        f = np.zeros((height, width, channels), np.uint8)
        f[..., 0] = 40
        f[4:12, 2 * t : 2 * t + 8] = (200, 30, 90, 255)[:channels]
        frames.append(f)
    return frames


def test_gif_round_trip_keeps_frames_pixels_and_frame_rate(tmp_path):
    frames = _frames(6, 24, 32)
    path = write_video(tmp_path / "sub" / "clip.gif", frames, fps=20)
    back = iio.imread(path, index=None)
    assert back.shape == (6, 24, 32, 3)
    np.testing.assert_array_equal(back, np.stack(frames))
    assert iio.immeta(path, index=0)["duration"] == pytest.approx(50, abs=1)


def test_mp4_round_trip_keeps_frame_count_size_and_content(tmp_path):
    # 49 x 65 RGBA: MP4 (yuv420p) needs even sizes, so the odd last row and column are dropped
    frames = _frames(7, 49, 65, channels=4)
    path = write_video(tmp_path / "clip.MP4", frames, fps=24)
    back = iio.imread(path, plugin="pyav", index=None)
    assert back.shape == (7, 48, 64, 3)
    error = np.abs(back.astype(int) - np.stack(frames)[:, :48, :64, :3].astype(int)).mean()
    assert error < 8  # lossy, but the same picture
    assert iio.immeta(path, plugin="pyav")["fps"] == pytest.approx(24)


def test_unknown_suffix_and_empty_input_are_user_errors(tmp_path):
    with pytest.raises(UserError, match=r"clip\.avi: expected a file name ending in \.gif or \.mp4"):
        write_video(tmp_path / "clip.avi", _frames(2, 8, 8), fps=10)
    with pytest.raises(UserError, match="no frames"):
        write_video(tmp_path / "clip.gif", [], fps=10)
    assert list(tmp_path.iterdir()) == []


def test_eval_writes_the_first_episode_as_a_video(tmp_path):
    from ma2cl.collect.registry import env_options
    from ma2cl.finetune.evaluate import run_episodes

    class Hover:
        def act_batch(self, obs, global_state):  # obs [K, N, 12] -> zero pid actions [K, N, 3]
            return np.zeros((*obs.shape[:2], 3), np.float32)

    env = env_options("drones/flock", agents=2, episode_steps=3)
    with pytest.raises(UserError, match=r"--video .*ep\.avi: expected a file name ending in \.gif or \.mp4"):
        run_episodes(Hover(), env, [0], video=tmp_path / "ep.avi")
    assert run_episodes(Hover(), env, [0], video=tmp_path / "ep.mp4")["lengths"] == [3]
    frames = iio.imread(tmp_path / "ep.mp4", plugin="pyav", index=None)
    assert frames.shape == (3, 240, 320, 3)  # the reset frame and one per step while the episode runs
