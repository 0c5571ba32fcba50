"""Inputs that used to end in a traceback (or a silent wrong result) and are now one error naming the file,
flag or value: damaged checkpoints and dataset metadata, environment arguments, the dataset builder's --out.

None of these builds an MJX model or trains: the checks run before any such work."""

import pathlib
import re
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.core import Env
from mee_jax.data import build
from mee_jax.data.checks import describe_dataset
from mee_jax.data.rlds import DatasetFileError, open_builder
from mee_jax.training import checkpoint

# ---------------------------------------------------------------------------------------------------------
# checkpoints


def tiny_state(step: int) -> dict:
    return {"params": {"w": np.full((3, 2), step, np.float32)}, "step": np.int32(step)}


@pytest.fixture
def run_dir(tmp_path) -> pathlib.Path:
    """A run directory with checkpoints 1, 2 and 3 of a tiny state."""
    manager = checkpoint.manager(tmp_path)
    for step in (1, 2, 3):
        checkpoint.save(manager, step, tiny_state(step), {"step": step})
    return tmp_path


@pytest.mark.parametrize("deleted", ["meta", "state/_METADATA", "state/manifest.ocdbt"])
def test_a_checkpoint_missing_a_file_names_it_and_offers_the_previous_one(run_dir, deleted):
    target = run_dir / "checkpoints" / "3" / deleted
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    missing = "meta/metadata" if deleted == "meta" else deleted
    expected = (f"checkpoint {run_dir.absolute() / 'checkpoints' / '3'} cannot be restored (missing {missing}); "
                f"checkpoint 2 before it is intact: delete")
    with pytest.raises(checkpoint.CheckpointError, match=expected.replace("(", r"\(").replace(")", r"\)")):
        checkpoint.restore_meta(run_dir)
    with pytest.raises(checkpoint.CheckpointError, match="--step 2"):
        checkpoint.restore(checkpoint.manager(run_dir), tiny_state(0))
    with pytest.raises(checkpoint.CheckpointError, match="cannot be restored"):
        checkpoint.restore_params(run_dir, tiny_state(0)["params"], step=3, key="w")
    # The earlier checkpoint offered restores, with its own values.
    step, meta = checkpoint.restore_meta(run_dir, step=2)
    assert (step, meta) == (2, {"step": 2})
    state, _ = checkpoint.restore(checkpoint.manager(run_dir), tiny_state(0), step=2)
    np.testing.assert_array_equal(state["params"]["w"], np.full((3, 2), 2.0))


def test_a_truncated_data_file_is_one_error_naming_the_checkpoint(run_dir):
    data_files = sorted((run_dir / "checkpoints" / "3" / "state").glob("**/d/*"))
    assert data_files
    for path in data_files:
        path.write_bytes(path.read_bytes()[:10])
    with pytest.raises(checkpoint.CheckpointError, match=r"checkpoints/3 cannot be restored \(.*checkpoint 2"):
        checkpoint.restore(checkpoint.manager(run_dir), tiny_state(0))


def test_no_intact_earlier_checkpoint_is_said(run_dir):
    for step in ("1", "2", "3"):
        (run_dir / "checkpoints" / step / "state" / "_METADATA").unlink()
    with pytest.raises(checkpoint.CheckpointError, match="no earlier checkpoint is intact"):
        checkpoint.restore_meta(run_dir)


# ---------------------------------------------------------------------------------------------------------
# dataset metadata


@pytest.mark.parametrize("text", ['{"name": "spatial", "version": ', '{"name": 5}', "\x00\x01 not json"])
def test_a_corrupted_dataset_info_names_the_file(tmp_path, text):
    (tmp_path / "dataset_info.json").write_text(text)
    for read in (open_builder, describe_dataset):
        with pytest.raises(DatasetFileError, match=f"{tmp_path / 'dataset_info.json'}: not a readable dataset_info"):
            read(tmp_path)


def test_build_refuses_an_out_that_is_a_file(tmp_path, capsys):
    out = tmp_path / "a_file"
    out.write_text("x")
    with pytest.raises(SystemExit) as exit_info:
        build.main(["--suite", "spatial", "--out", str(out)])
    assert exit_info.value.code == 2
    assert f"--out {out} is a file: it must be the directory that holds the datasets" in capsys.readouterr().err
    assert out.read_text() == "x"


# ---------------------------------------------------------------------------------------------------------
# environment arguments (checked before the environment is built or used, so no model is needed here)


@pytest.mark.parametrize("size", [0, -5, 2.5, True])
def test_make_refuses_an_image_size_below_one_pixel_at_once(size):
    with pytest.raises(ValueError, match=f"image_size must be an integer >= 1 \\(camera pixels\\), got {size!r}"):
        envs.make("spatial", image_size=size)


@pytest.mark.parametrize("num", [0, -3])
def test_initial_states_refuses_a_count_below_one(num):
    with pytest.raises(ValueError, match=f"num must be an integer >= 1 \\(initial states\\), got {num}"):
        Env.initial_states(None, 0, num)


@pytest.mark.parametrize("shape", [(5,), (1,), (2, 7), ()])
def test_step_refuses_an_action_of_another_shape(shape):
    message = f"action must have shape (7,) (one environment; vmap for a batch), got shape {shape}"
    with pytest.raises(ValueError, match=re.escape(message)):
        Env.step(None, None, jnp.zeros(shape))


# ---------------------------------------------------------------------------------------------------------
# files of a run or a study


@pytest.mark.parametrize("text", ["{truncated", "[1, 2]", '{"type": "word"}', '{"type": "bpe", "words": []}'])
def test_a_bad_tokenizer_file_names_itself(tmp_path, text):
    from mee_jax.data.tokenizer import InstructionTokenizer

    path = tmp_path / "tokenizer.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=re.escape(f"{path}: not a readable tokenizer file (")):
        InstructionTokenizer.load(path)


def test_study_report_only_on_a_directory_without_a_study_names_it(tmp_path, monkeypatch):
    from mee_jax import platform
    from mee_jax.study import __main__ as study_cli

    monkeypatch.setattr(platform, "configure", lambda **_: None)  # the test process keeps its JAX settings
    with pytest.raises(SystemExit) as exit_info:
        study_cli.main(["--out", str(tmp_path), "--report-only"])
    message = str(exit_info.value.code)
    assert f"--report-only: {tmp_path} holds no study (no {tmp_path / 'runs'}/)" in message, message
    assert ".tmp" not in message and not any(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------------------
# sizes that cannot fit in memory


def test_memory_floors_are_the_arrays_that_must_exist_at_once():
    from mee_jax.data import memory

    # One rollout batch of 64 episodes of 300 steps, two 64-px RGB cameras in uint8, plus 10 × 50 × 300 steps of
    # state (8) and action (7) in float32.
    assert memory.build_bytes(num_tasks=10, demos_per_task=50, max_steps=300, image_size=64, cameras=2,
                              rollout_batch=64) == 64 * 300 * 2 * 64 * 64 * 3 + 10 * 50 * 300 * 15 * 4
    assert memory.build_bytes(num_tasks=10, demos_per_task=50, max_steps=300, image_size=64, cameras=0,
                              rollout_batch=64) == 10 * 50 * 300 * 15 * 4
    assert memory.training_bytes(batch_size=8, history=4, image_size=16, cameras=2) == 8 * 4 * 2 * 16 * 16 * 3 * 4
    assert memory.training_bytes(batch_size=8, history=4, image_size=16, cameras=1) == 8 * 4 * 16 * 16 * 3 * 4
    assert memory.training_bytes(batch_size=8, history=4, image_size=16, cameras=0) == 0
    memory.check_fits(10, "a small thing", available=10)
    with pytest.raises(memory.InsufficientMemoryError, match=r"a big thing needs at least 2\.0 GiB, but 1\.0 GiB"):
        memory.check_fits(2 * 2**30, "a big thing", available=2**30)


def test_a_run_at_image_size_10000_is_refused_before_its_run_directory(tmp_path):
    import dataclasses

    from mee_jax.data.memory import InsufficientMemoryError
    from mee_jax.training.config import PRESETS
    from mee_jax.training.loop import train

    config = dataclasses.replace(PRESETS["demo"], observation="rgb", image_size=10_000, steps=10)
    with pytest.raises(InsufficientMemoryError, match=r"training at image_size 10000 .* needs at least [\d,.]+ GiB"):
        train(config, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_build_of_a_billion_demos_is_refused_before_it_starts(tmp_path, capsys, monkeypatch):
    from mee_jax import platform

    monkeypatch.setattr(platform, "configure", lambda **_: None)  # the test process keeps its JAX settings
    (tmp_path / "spatial_lowdim" / "incomplete.abc").mkdir(parents=True)  # what a killed build left
    with pytest.raises(SystemExit) as exit_info:
        build.main(["--suite", "spatial", "--low-dim", "--demos-per-task", "1000000000", "--out", str(tmp_path)])
    assert exit_info.value.code == 1
    assert "building spatial_lowdim (1000000000 demos per task" in capsys.readouterr().err
    assert not (tmp_path / "spatial_lowdim" / "incomplete.abc").exists()
    assert not list((tmp_path / "spatial_lowdim").iterdir())
