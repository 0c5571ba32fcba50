"""What a dataset build or a training run needs in memory at the least, against what the machine has free.

A size flag has no upper bound of its own (``--image-size 10000`` and ``--demos-per-task 1000000000`` are
integers like any other): unchecked, such a run grew to the machine's memory and was killed, leaving partial
files. The estimates here are lower bounds from the sizes alone (the arrays that must exist at once), so a
refusal is certain to be right and a run that passes may still need more.
"""

from __future__ import annotations

import os

from mee_jax.batch import ACTION_DIM, STATE_DIM

CHANNELS = 3
FLOAT_BYTES = 4


class InsufficientMemoryError(ValueError):
    """A build or run that cannot fit: the message names the estimate, what it counts, and what is free."""


def available_bytes() -> int:
    """Memory free for a new process: ``MemAvailable`` of /proc/meminfo, else free physical pages."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_fits(needed: int, what: str, available: int | None = None) -> None:
    """Refuses ``needed`` bytes (a lower bound, described by ``what``) beyond the ``available`` memory."""
    available = available_bytes() if available is None else available
    if needed > available:
        raise InsufficientMemoryError(
            f"{what} needs at least {needed / 2**30:,.1f} GiB, but {available / 2**30:,.1f} GiB of memory is "
            "available: choose smaller sizes"
        )


def build_bytes(*, num_tasks: int, demos_per_task: int, max_steps: int, image_size: int, cameras: int,
                rollout_batch: int) -> int:
    """A build's floor: one rollout batch of recorded frames (uint8) of its ``cameras`` (how many: 2 for agent
    view and wrist, 1 for Bridge, 0 for a low-dim build) plus the state and action of every kept step, which
    the build holds for its statistics."""
    frames = rollout_batch * max_steps * cameras * image_size**2 * CHANNELS
    light = num_tasks * demos_per_task * max_steps * (STATE_DIM + ACTION_DIM) * FLOAT_BYTES
    return frames + light


def training_bytes(*, batch_size: int, history: int, image_size: int, cameras: int) -> int:
    """A run's floor: one training batch of the images of its ``cameras`` (how many; 0 for a camera-less
    policy) as float32 (the input the policy is given)."""
    return batch_size * history * cameras * image_size**2 * CHANNELS * FLOAT_BYTES
