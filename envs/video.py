"""Writing episode frames as a video file, GIF or MP4: the one writer of ``envs.show`` and ``eval.py --videos``.

It lives in ``envs`` (which never imports ``mee_jax``) so that both can use it: ``mee_jax.evaluation.videos``
imports it from here. GIFs are written with Pillow (palette images, looping, any size); MP4s (H.264, yuv420p,
which every browser and player plays) with imageio's FFMPEG plugin and the ffmpeg binary that imageio-ffmpeg
bundles. Both come with the ``train`` extra and are imported only when a video is written.
"""

from __future__ import annotations

import pathlib

import numpy as np

VIDEO_FORMATS = ("gif", "mp4")
# H.264's constant-rate factor: 18 is visually lossless for these flat-shaded renders (smaller is closer).
MP4_CRF = 18


def video_format_of(path: str | pathlib.Path) -> str:
    """``"gif"`` or ``"mp4"`` from a path's suffix; any other suffix is a ``ValueError`` naming the path."""
    suffix = pathlib.Path(path).suffix.lower().lstrip(".")
    if suffix not in VIDEO_FORMATS:
        raise ValueError(f"{path}: a video path must end in one of {tuple('.' + f for f in VIDEO_FORMATS)}")
    return suffix


def require_writer(video_format: str) -> None:
    """Fails now, not after an evaluation, when ``video_format`` is unknown or its writer is not installed."""
    if video_format not in VIDEO_FORMATS:
        raise ValueError(f"video format {video_format!r}: expected one of {VIDEO_FORMATS}")
    if video_format == "mp4":
        _mp4_writer_module(f"--video-format {video_format}")


def _mp4_writer_module(source: str):
    """imageio's v2 API, once imageio-ffmpeg (the ffmpeg binary its FFMPEG plugin runs) is known to import."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401
    except ImportError as error:
        raise ImportError(f"{source}: writing MP4 needs imageio and imageio-ffmpeg (pip install -e '.[train]'); "
                          f"--video-format gif needs neither ({error})") from error
    return imageio


def upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, H·scale, W·scale, 3), each pixel repeated (nearest neighbour, crisp pixels)."""
    if scale < 1:
        raise ValueError(f"scale must be an integer >= 1, got {scale}")
    return frames.repeat(scale, axis=1).repeat(scale, axis=2)


def write_video(frames: np.ndarray, path: str | pathlib.Path, *, scale: int = 2, fps: float = 20) -> pathlib.Path:
    """Writes ``frames`` (T, H, W, 3) uint8, each pixel upscaled ``scale`` times, as a looping GIF or an MP4,
    chosen by the suffix of ``path`` (``.gif`` or ``.mp4``); returns the path.

    An MP4 (yuv420p) needs an even height and width: an odd one gets its last row or column repeated.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"{path}: frames must be (T >= 1, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    if not fps > 0:
        raise ValueError(f"{path}: fps must be > 0, got {fps}")
    video_format = video_format_of(path)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = upscale(frames, scale)
    if video_format == "gif":
        _write_gif(frames, path, fps)
    else:
        _write_mp4(frames, path, fps)
    return path


def _write_gif(frames: np.ndarray, path: pathlib.Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)


def _write_mp4(frames: np.ndarray, path: pathlib.Path, fps: float) -> None:
    imageio = _mp4_writer_module(str(path))
    height, width = frames.shape[1:3]
    frames = np.pad(frames, ((0, 0), (0, height % 2), (0, width % 2), (0, 0)), mode="edge")
    writer = imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p",
                                macro_block_size=2, ffmpeg_params=["-crf", str(MP4_CRF)], ffmpeg_log_level="error")
    try:
        for frame in frames:
            writer.append_data(frame)
    finally:
        writer.close()
