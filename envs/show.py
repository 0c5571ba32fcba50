"""Write a GIF or MP4 (and optionally a PNG still) of an expert episode: agent view and wrist view side by side
(Bridge: its one third-person view).

    python -m envs.show --suite spatial --task 3 --out episode.gif [--still still.png] [--image-size 128]
    python -m envs.show --suite spatial --task 3 --out episode.mp4       # the format follows the suffix, or
    python -m envs.show --suite spatial --task 3 --out episode --video-format mp4   # writes episode.mp4
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import numpy as np
from PIL import Image

import envs
from envs import experts, xla_cpu
from envs.rollout import rollout
from envs.video import VIDEO_FORMATS, require_writer, upscale, write_video

# The expert episodes' playback rate (frames per second; each frame is one control step).
FPS = 10


def episode_frames(suite: str, task: int, trial: int = 0, seed: int = 0, image_size: int = 128,
                   max_steps: int | None = None) -> tuple[np.ndarray, bool]:
    """(frames (T, H, C·W, 3) uint8 up to the episode's end, C = the suite's cameras, success) of the expert from
    initial state ``trial``."""
    env = envs.make(suite, image_size=image_size)
    initial = jax.tree.map(lambda x: x[trial:trial + 1], env.initial_states(task, trial + 1, seed))
    result = rollout(env, experts.expert_policy(env), initial, max_steps or env.max_steps, jax.random.PRNGKey(seed),
                     record=True)
    trajectory = result.trajectory
    length = int(result.length[0])
    views = [np.asarray(trajectory[key][0]) for key in env.cameras]  # agent view (and wrist view where there is one)
    frames = np.concatenate(views, 2)
    return frames[:length + 1], bool(result.success[0])


def main() -> None:
    xla_cpu.configure_cpu()  # envs never imports mee_jax: its CPU settings alone (envs.xla_cpu)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="spatial", choices=envs.SUITES)
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--trial", type=int, default=0, help="index of the evaluation initial state")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--scale", type=int, default=2, help="pixel upscaling of the output")
    parser.add_argument("--out", required=True, help="video path (.gif or .mp4; other suffixes get --video-format's)")
    parser.add_argument("--video-format", choices=VIDEO_FORMATS,
                        help="gif or mp4 (default: from --out's suffix, else gif)")
    parser.add_argument("--still", help="also write this frame as a PNG (see --still-step)")
    parser.add_argument("--still-step", type=int, default=0)
    args = parser.parse_args()
    try:
        out = video_path(args.out, args.video_format)
        require_writer(out.suffix[1:])
    except (ValueError, ImportError) as error:  # before the rollout, not after it
        parser.error(str(error))

    frames, success = episode_frames(args.suite, args.task, args.trial, args.seed, args.image_size)
    write_video(frames, out, scale=args.scale, fps=FPS)
    if args.still:
        still = upscale(frames[min(args.still_step, len(frames) - 1)][None], args.scale)[0]
        Image.fromarray(still).save(args.still, optimize=True)
    print(f"{args.suite} task {args.task}: {envs.suite_instructions(args.suite)[args.task]!r} — "
          f"{'success' if success else 'failure'} after {len(frames) - 1} steps; wrote {out}")


def video_path(out: str, video_format: str | None) -> pathlib.Path:
    """``--out`` with ``--video-format``: a ``.gif``/``.mp4`` suffix gives the format (a different explicit one is
    an error naming both); any other path gets the format's suffix (default gif) appended."""
    path = pathlib.Path(out)
    suffix = path.suffix.lower().lstrip(".")
    if suffix in VIDEO_FORMATS:
        if video_format is not None and video_format != suffix:
            raise ValueError(f"--out {out} is a .{suffix} path but --video-format is {video_format}")
        return path
    return path.with_name(path.name + "." + (video_format or "gif"))


if __name__ == "__main__":
    main()
