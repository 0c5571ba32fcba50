"""Orbax checkpoints of a run: the train state plus what evaluation needs to rebuild the policy.

A checkpoint holds ``state`` (step, params, optimizer state) and ``meta`` (JSON: the resolved config, the
normalisation statistics, the tokenizer, the data regime record). Orbax writes each checkpoint into a
temporary directory and renames it when complete, so a run killed at any moment (SIGKILL included) leaves
only whole checkpoints behind; ``keep`` bounds how many are kept.
"""

from __future__ import annotations

import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

CHECKPOINT_DIR = "checkpoints"
# The files without which orbax cannot restore a checkpoint (it answered their absence with a KeyError or a
# TypeError naming neither file nor checkpoint).
REQUIRED_FILES = ("meta/metadata", "state/_METADATA", "state/manifest.ocdbt")


class CheckpointError(ValueError):
    """A checkpoint that cannot be restored: the message names it, what is wrong, and an intact earlier one."""


def _missing_files(step_dir: pathlib.Path) -> list[str]:
    return [name for name in REQUIRED_FILES if not (step_dir / name).is_file()]


def _damaged(directory: pathlib.Path, step: int, problem: str) -> CheckpointError:
    """The error for checkpoint ``step`` of ``directory``, offering the latest earlier checkpoint with all its
    files (its data may still be damaged: that shows when it is restored)."""
    earlier = sorted((int(path.name) for path in directory.iterdir() if path.name.isdigit() and int(path.name) < step),
                     reverse=True)
    intact = next((other for other in earlier if not _missing_files(directory / str(other))), None)
    offer = (f"checkpoint {intact} before it is intact: delete {directory / str(step)} to resume from it, or "
             f"evaluate it with --step {intact}" if intact is not None else "no earlier checkpoint is intact")
    return CheckpointError(f"checkpoint {directory / str(step)} cannot be restored ({problem}); {offer}")


def _restoring(directory: pathlib.Path, step: int, read: Any) -> Any:
    """``read()`` of checkpoint ``step``, with a missing file or an orbax failure (a truncated or deleted data
    file) as one :class:`CheckpointError`."""
    missing = _missing_files(directory / str(step))
    if missing:
        raise _damaged(directory, step, f"missing {', '.join(missing)}")
    try:
        return read()
    except Exception as error:  # orbax's many ways to fail on damaged files; the message keeps its first line
        first_line = (str(error).strip().splitlines() or [""])[0][:200]
        raise _damaged(directory, step, f"{type(error).__name__}: {first_line}") from error


def manager(run_dir: str | pathlib.Path, keep: int = 3) -> ocp.CheckpointManager:
    directory = pathlib.Path(run_dir).absolute() / CHECKPOINT_DIR
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(directory, options=options)


def save(checkpoints: ocp.CheckpointManager, step: int, state: Any, meta: dict) -> None:
    """Saves ``state`` (a host or single-device pytree; a train state as its ``checkpoint_tree()``) and
    ``meta`` as checkpoint ``step``."""
    if hasattr(state, "checkpoint_tree"):
        state = state.checkpoint_tree()
    host_state = jax.tree.map(np.asarray, jax.device_get(state))
    checkpoints.save(
        step, args=ocp.args.Composite(state=ocp.args.StandardSave(host_state), meta=ocp.args.JsonSave(meta))
    )
    checkpoints.wait_until_finished()


def restore(checkpoints: ocp.CheckpointManager, like_state: Any, step: int | None = None) -> tuple[Any, dict]:
    """The state and meta of checkpoint ``step`` (default: the latest), as host arrays structured like
    ``like_state`` (arrays or ``jax.ShapeDtypeStruct``s, e.g. from ``jax.eval_shape``)."""
    step = checkpoints.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {checkpoints.directory}")
    like_tree = like_state.checkpoint_tree() if hasattr(like_state, "checkpoint_tree") else like_state
    abstract = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), like_tree)
    restored = _restoring(pathlib.Path(checkpoints.directory), step, lambda: checkpoints.restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
    ))
    state = restored["state"]
    if hasattr(like_state, "from_checkpoint_tree"):
        state = like_state.from_checkpoint_tree(state)
    return state, restored["meta"]


def _saved_state_tree(reader: ocp.CheckpointManager, step: int) -> dict:
    """The metadata tree of checkpoint ``step``'s train state (array shapes and dtypes, no values)."""
    saved = reader.item_metadata(step)["state"]
    return getattr(saved, "tree", saved)


def _reader(run_dir: str | pathlib.Path) -> ocp.CheckpointManager:
    """A manager that reads single items of a run's checkpoints (metadata, a partial state)."""
    return ocp.CheckpointManager(
        pathlib.Path(run_dir).absolute() / CHECKPOINT_DIR,
        item_handlers={"state": ocp.PyTreeCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()},
    )


def restore_params(run_dir: str | pathlib.Path, like_params: Any, step: int, key: str = "params") -> Any:
    """Only the parameters of checkpoint ``step`` of a run, as host arrays structured like ``like_params``
    (arrays or ``jax.ShapeDtypeStruct``s): the optimizer state is neither read nor needed. ``key`` picks the
    trained parameters (``params``) or their moving average (``ema_params``, runs with ``--ema-decay``).

    The checkpoint's parameter tree and shapes must be those of ``like_params``: orbax restores a saved array
    of another shape without a word (an embedding of 13 rows into a policy built for 7), so a policy rebuilt
    from a config that no longer matches its checkpoint would otherwise run with the wrong parameters.
    """
    reader = _reader(run_dir)
    directory = pathlib.Path(reader.directory)
    saved = _restoring(directory, step, lambda: _saved_state_tree(reader, step))
    if key not in saved:
        raise ValueError(f"{run_dir} checkpoint {step} holds no {key!r} (it has {', '.join(sorted(saved))}); "
                         "a parameter average exists only in runs trained with --ema-decay")
    check_parameter_shapes(_shapes(saved[key]), _shapes(like_params), f"{run_dir} checkpoint {step}")
    abstract = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), like_params)
    restored = _restoring(directory, step, lambda: reader.restore(
        step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore({key: abstract}, partial_restore=True))
    ))
    return restored["state"][key]


def _shapes(params: Any) -> dict[str, tuple[int, ...]]:
    """``{"['params']['head']['kernel']": (64, 7), ...}`` for a tree of arrays or array metadata."""
    leaves = jax.tree_util.tree_leaves_with_path(params)
    return {jax.tree_util.keystr(path): tuple(leaf.shape) for path, leaf in leaves}


def check_parameter_shapes(
    saved: dict[str, tuple[int, ...]], expected: dict[str, tuple[int, ...]], source: str, *, shown: int = 3
) -> None:
    """Refuses a checkpoint whose parameters (path -> shape) are not those of the policy to restore into,
    naming ``source``, the first ``shown`` differing paths and both shapes of each."""
    problems = [f"{path} is {saved[path]} in the checkpoint but {expected[path]} in the policy"
                for path in expected if path in saved and saved[path] != expected[path]]
    problems += [f"{path} {expected[path]} is missing from the checkpoint"
                 for path in expected if path not in saved]
    problems += [f"{path} {saved[path]} is in the checkpoint but not in the policy"
                 for path in saved if path not in expected]
    if problems:
        more = f" (and {len(problems) - shown} more)" if len(problems) > shown else ""
        listed = "; parameter ".join(problems[:shown])
        raise ValueError(f"{source}: its parameters do not fit the policy its config builds (another "
                         f"vocabulary size, model preset, policy or observation?): parameter {listed}{more}")


def restore_meta(run_dir: str | pathlib.Path, step: int | None = None) -> tuple[int, dict]:
    """Only the JSON meta of a run's checkpoint (latest by default) and its step."""
    if not (pathlib.Path(run_dir) / CHECKPOINT_DIR).is_dir():
        raise FileNotFoundError(f"{run_dir}: not a training run directory (it has no {CHECKPOINT_DIR}/)")
    checkpoints = manager(run_dir)
    step = checkpoints.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{run_dir}: no checkpoint under {checkpoints.directory}")
    restored = _restoring(pathlib.Path(checkpoints.directory), step,
                          lambda: checkpoints.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())))
    return step, restored["meta"]
