"""Write a GIF (and optionally a PNG still) of an expert episode: agent view and wrist view side by side.

    python -m envs.show --suite spatial --task 3 --out episode.gif [--still still.png] [--image-size 128]
"""

from __future__ import annotations

import argparse

import jax
import numpy as np
from PIL import Image

import envs
from envs import experts, platform
from envs.rollout import rollout


def episode_frames(suite: str, task: int, trial: int = 0, seed: int = 0, image_size: int = 128,
                   max_steps: int | None = None) -> tuple[np.ndarray, bool]:
    """(frames (T, H, 2W, 3) uint8 up to the episode's end, success) of the expert from initial state ``trial``."""
    env = envs.make(suite, image_size=image_size)
    initial = jax.tree.map(lambda x: x[trial:trial + 1], env.initial_states(task, trial + 1, seed))
    result = rollout(env, experts.expert_policy(env), initial, max_steps or env.max_steps, jax.random.PRNGKey(seed),
                     record=True)
    trajectory = result.trajectory
    length = int(result.length[0])
    frames = np.concatenate([np.asarray(trajectory["image"][0]), np.asarray(trajectory["wrist_image"][0])], 2)
    return frames[:length + 1], bool(result.success[0])


def main() -> None:
    platform.configure()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="spatial", choices=envs.SUITES)
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--trial", type=int, default=0, help="index of the evaluation initial state")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--scale", type=int, default=2, help="pixel upscaling of the output")
    parser.add_argument("--out", required=True, help="GIF path")
    parser.add_argument("--still", help="also write this frame as a PNG (see --still-step)")
    parser.add_argument("--still-step", type=int, default=0)
    args = parser.parse_args()

    frames, success = episode_frames(args.suite, args.task, args.trial, args.seed, args.image_size)
    size = (frames.shape[2] * args.scale, frames.shape[1] * args.scale)
    images = [Image.fromarray(frame).resize(size, Image.NEAREST) for frame in frames]
    images[0].save(args.out, save_all=True, append_images=images[1:], duration=100, loop=0)
    if args.still:
        images[min(args.still_step, len(images) - 1)].save(args.still, optimize=True)
    print(f"{args.suite} task {args.task}: {envs.suite_instructions(args.suite)[args.task]!r} — "
          f"{'success' if success else 'failure'} after {len(frames) - 1} steps; wrote {args.out}")


if __name__ == "__main__":
    main()
