"""envs.video: frames written as MP4 and GIF and read back, the format chosen by the path; envs.show's --out."""

import pathlib
import subprocess
import sys

import imageio.v2 as imageio
import imageio_ffmpeg
import numpy as np
import pytest
from PIL import Image, ImageSequence

from envs.show import video_path
from envs.video import require_writer, video_format_of, write_video

REPO = pathlib.Path(__file__).resolve().parents[1]


def smooth_frames(num_frames: int, height: int, width: int) -> np.ndarray:
    """(T, H, W, 3) uint8: colour ramps that move over time, the kind of content H.264 keeps close."""
    y, x = np.mgrid[0:height, 0:width]
    frames = [np.stack([(x * 6 + 9 * t) % 256, y * 255 // max(height - 1, 1), np.full_like(x, 60 + 10 * t)], -1)
              for t in range(num_frames)]
    return np.stack(frames).astype(np.uint8)


def read_mp4(path: pathlib.Path) -> np.ndarray:
    return np.stack(imageio.mimread(path, format="FFMPEG", memtest=False))


def test_mp4_reads_back_with_its_frames_shape_rate_and_pixels(tmp_path):
    frames = smooth_frames(12, 16, 32)
    path = write_video(frames, tmp_path / "sub" / "episode.mp4", scale=2, fps=20)
    assert path == tmp_path / "sub" / "episode.mp4"
    assert path.read_bytes()[4:8] == b"ftyp"  # an ISO base-media (MP4) file
    back = read_mp4(path)
    expected = frames.repeat(2, axis=1).repeat(2, axis=2)  # each pixel upscaled 2x
    assert back.shape == expected.shape == (12, 32, 64, 3) and back.dtype == np.uint8
    error = np.abs(back.astype(np.int16) - expected)
    assert error.mean() < 3 and np.percentile(error, 99) <= 12, (error.mean(), error.max())
    # ffmpeg itself counts the frames and the duration (12 frames at 20 fps).
    count, seconds = imageio_ffmpeg.count_frames_and_secs(str(path))
    assert count == 12 and seconds == pytest.approx(0.6, abs=0.05)
    with imageio.get_reader(path, format="FFMPEG") as reader:
        meta = reader.get_meta_data()
    assert meta["fps"] == pytest.approx(20) and meta["codec"] == "h264"


def test_mp4_pads_an_odd_size_with_its_last_row_and_column(tmp_path):
    frames = smooth_frames(3, 15, 31)
    back = read_mp4(write_video(frames, tmp_path / "odd.mp4", scale=1))
    assert back.shape == (3, 16, 32, 3)  # yuv420p needs even sizes
    back = back.astype(np.int16)
    # Unscaled, every pixel is next to a colour step that 4:2:0 chroma subsampling shares out: a looser bound.
    assert np.abs(back[:, :15, :31] - frames).mean() < 6
    # The added row and column repeat the last ones (edge padding, not black).
    assert np.abs(back[:, 15] - back[:, 14]).mean() < 6 and np.abs(back[:, :, 31] - back[:, :, 30]).mean() < 6
    assert np.abs(back[:, 15]).mean() > 50 and np.abs(back[:, :, 31]).mean() > 50


def test_gif_reads_back_with_its_frames_size_durations_and_pixels(tmp_path):
    frames = smooth_frames(5, 8, 16)
    path = write_video(frames, tmp_path / "episode.gif", scale=3, fps=10)
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.size == (48, 24) and gif.info["loop"] == 0
        decoded = [(np.asarray(frame.convert("RGB")), frame.info["duration"]) for frame in ImageSequence.Iterator(gif)]
    assert [duration for _, duration in decoded] == [100] * 5
    expected = frames.repeat(3, axis=1).repeat(3, axis=2)
    error = np.abs(np.stack([image for image, _ in decoded]).astype(np.int16) - expected)
    assert error.mean() < 4  # a 256-colour palette per frame


@pytest.mark.parametrize("frames, message", [
    (np.zeros((0, 4, 4, 3), np.uint8), r"\(T >= 1, H, W, 3\) uint8, got \(0, 4, 4, 3\) uint8"),
    (np.zeros((2, 4, 4, 3), np.float32), r"got \(2, 4, 4, 3\) float32"),
    (np.zeros((2, 4, 4), np.uint8), r"got \(2, 4, 4\) uint8"),
])
def test_bad_frames_are_refused_naming_the_path(tmp_path, frames, message):
    with pytest.raises(ValueError, match=f"{tmp_path / 'x.mp4'}: frames must be .*{message}"):
        write_video(frames, tmp_path / "x.mp4")
    assert not (tmp_path / "x.mp4").exists()


def test_the_suffix_chooses_the_format():
    assert video_format_of("a/b.GIF") == "gif" and video_format_of("b.mp4") == "mp4"
    with pytest.raises(ValueError, match=r"episode.avi: a video path must end in one of \('.gif', '.mp4'\)"):
        video_format_of("episode.avi")
    with pytest.raises(ValueError, match=r"video format 'webm': expected one of \('gif', 'mp4'\)"):
        require_writer("webm")
    require_writer("mp4")  # installed here: no error


def test_show_out_path_and_video_format():
    assert video_path("ep.mp4", None) == pathlib.Path("ep.mp4")
    assert video_path("ep.gif", "gif") == pathlib.Path("ep.gif")
    assert video_path("runs/ep", "mp4") == pathlib.Path("runs/ep.mp4")
    assert video_path("runs/ep", None) == pathlib.Path("runs/ep.gif")
    with pytest.raises(ValueError, match="--out ep.gif is a .gif path but --video-format is mp4"):
        video_path("ep.gif", "mp4")


@pytest.mark.parametrize("command, message", [
    (["-m", "envs.show", "--out", "x.gif", "--video-format", "mp4"], "--out x.gif is a .gif path but"),
    (["-m", "envs.show", "--out", "x", "--video-format", "webm"], "argument --video-format: invalid choice"),
    (["eval.py", "--checkpoint", "RUN", "--video-format", "webm"], "argument --video-format: invalid choice"),
])
def test_the_command_lines_refuse_a_bad_video_format_before_any_work(tmp_path, command, message):
    result = subprocess.run([sys.executable, *command], cwd=REPO, capture_output=True, text=True, check=False,
                            timeout=300)
    assert result.returncode == 2 and message in result.stderr, result.stderr[-2000:]
    assert not (REPO / "x.gif").exists() and not (REPO / "x").exists()
