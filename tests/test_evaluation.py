"""Evaluation of trained runs: Wilson intervals, the paper's table, the JSON report and episode videos."""

import dataclasses
import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image, ImageSequence

from mee_jax.data.loader import save_dataset_statistics
from mee_jax.data.rlds import write_dataset
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode
from mee_jax.evaluation.report import (
    evaluate_run,
    format_table,
    record_run_videos,
    wilson_interval,
)
from mee_jax.training.config import PRESETS
from mee_jax.training.loop import train

REPO = pathlib.Path(__file__).resolve().parents[1]

IMAGE_SIZE = 16


@pytest.mark.parametrize("successes, trials, expected", [
    # Textbook Wilson 95% intervals (z = 1.96).
    (0, 10, (0.0, 0.2775)),
    (5, 10, (0.2366, 0.7634)),
    (50, 50, (0.9287, 1.0)),
    (0, 0, (0.0, 1.0)),
])
def test_wilson_interval(successes, trials, expected):
    assert wilson_interval(successes, trials) == pytest.approx(expected, abs=1e-4)


def test_table_has_one_row_per_method_with_suite_rates_and_average():
    def report(spatial, goal):
        suites = {"spatial": {"success_rate": spatial, "tasks": []}, "goal": {"success_rate": goal, "tasks": []}}
        return {"suites": suites, "average": (spatial + goal) / 2}

    lines = format_table({"MSE": report(0.5, 0.25), "T-MEE": report(0.75, 0.5)}).splitlines()
    assert lines[0].split() == ["Method", "Spatial", "Goal", "Avg"]  # the paper's suite order
    assert lines[2].split() == ["MSE", "50.0", "25.0", "37.5"]
    assert lines[3].split() == ["T-MEE", "75.0", "50.0", "62.5"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A tiny policy trained for 3 steps on synthetic episodes (it will not succeed; the plumbing is tested)."""
    root = tmp_path_factory.mktemp("datasets")
    episodes = [synthetic_episode(seed, num_steps=12, image_size=IMAGE_SIZE, task_id=seed % 3) for seed in range(4)]
    dataset = write_dataset(episodes, root=root, name="synthetic_16px", image_size=IMAGE_SIZE, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    save_dataset_statistics(dataset, episodes)
    config = dataclasses.replace(PRESETS["demo"], dataset_dir=str(dataset), observation="rgb", model_preset="tiny",
                                 image_size=IMAGE_SIZE, batch_size=4,
                                 steps=3, log_every=1, checkpoint_every=3, eval_trials=0)
    return train(config, tmp_path_factory.mktemp("runs") / "run")


@pytest.mark.slow
def test_evaluate_run_report_schema(run_dir):
    report = evaluate_run(run_dir, suites=["spatial"], trials=1)
    assert set(report) == {"suites", "average", "checkpoint_step", "params"}
    assert report["params"] == "deployed"  # which of the checkpoint's parameters ran (--params)
    suite = report["suites"]["spatial"]
    assert len(suite["tasks"]) == 10
    for task in suite["tasks"]:
        assert set(task) == {"instruction", "successes", "trials", "success_rate", "ci95"}
        assert task["trials"] == 1 and task["successes"] in (0, 1)
        assert task["success_rate"] == task["successes"] / task["trials"]
        assert task["ci95"] == wilson_interval(task["successes"], 1)
    successes = sum(task["successes"] for task in suite["tasks"])
    assert suite["success_rate"] == successes / 10 == report["average"]
    assert suite["ci95"] == wilson_interval(successes, 10)
    json.dumps(report)  # the report is plain JSON


@pytest.mark.slow
def test_videos_are_gifs_of_both_cameras_up_to_the_episode_end(run_dir, tmp_path):
    paths = record_run_videos(run_dir, suites=["spatial"], videos=2, video_dir=tmp_path)
    assert [path.name.rsplit("_", 1)[0] for path in paths] == ["spatial_task00", "spatial_task01"]
    for path in paths:
        assert path.name.endswith(("_success.gif", "_failure.gif"))
        with Image.open(path) as gif:
            assert gif.size == (2 * 2 * IMAGE_SIZE, 2 * IMAGE_SIZE)  # agent view | wrist view, upscaled 2x
            # One 50 ms frame per control step (the GIF merges repeated frames and adds up their durations);
            # a failed episode runs to the Spatial step limit of 220 steps.
            duration = sum(frame.info["duration"] for frame in ImageSequence.Iterator(gif))
            assert duration == 220 * 50 if path.name.endswith("_failure.gif") else 50 <= duration < 220 * 50


@pytest.mark.slow
def test_videos_as_mp4_have_one_frame_per_control_step(run_dir, tmp_path):
    import imageio.v2 as imageio

    paths = record_run_videos(run_dir, suites=["spatial"], videos=2, video_dir=tmp_path, video_format="mp4")
    assert [path.name.rsplit("_", 1)[0] for path in paths] == ["spatial_task00", "spatial_task01"]
    for path in paths:
        assert path.name.endswith(("_success.mp4", "_failure.mp4"))
        frames = np.stack(imageio.mimread(path, format="FFMPEG", memtest=False))
        assert frames.shape[1:] == (2 * IMAGE_SIZE, 2 * 2 * IMAGE_SIZE, 3)  # agent view | wrist view, 2x
        # Every control step is a frame (MP4 keeps repeats); a failed episode runs to the 220-step limit.
        assert len(frames) == 220 if path.name.endswith("_failure.mp4") else 1 <= len(frames) < 220
    with pytest.raises(ValueError, match=r"video format 'avi': expected one of \('gif', 'mp4'\)"):
        record_run_videos(run_dir, suites=["spatial"], videos=1, video_dir=tmp_path / "avi", video_format="avi")
    assert not (tmp_path / "avi").exists()


@pytest.mark.slow
def test_videos_of_a_camera_policy_keep_its_image_size(run_dir, tmp_path):
    with pytest.raises(ValueError, match=f"looks at {IMAGE_SIZE}-px camera images"):
        record_run_videos(run_dir, suites=["spatial"], videos=1, video_dir=tmp_path, image_size=2 * IMAGE_SIZE)
    assert not any(tmp_path.iterdir())


def test_eval_cli_names_a_directory_that_is_not_a_run(tmp_path):
    missing = tmp_path / "no_such_run"
    result = subprocess.run([sys.executable, "eval.py", "--checkpoint", str(missing), "--suites", "spatial"],
                            cwd=REPO, capture_output=True, text=True, check=False)
    assert result.returncode == 2  # argparse's usage error, not a traceback
    assert f"{missing}: not a training run directory" in result.stderr and "Traceback" not in result.stderr
    assert not missing.exists()  # nothing was created on the way


def test_eval_cli_refuses_execution_settings_without_a_checkpoint():
    result = subprocess.run([sys.executable, "eval.py", "--policy", "expert", "--suites", "bridge",
                             "--adaptive-ensemble", "7"], cwd=REPO, capture_output=True, text=True, check=False)
    assert result.returncode == 2 and "--adaptive-ensemble, --adaptive-alpha and --params need --checkpoint" in (
        result.stderr.replace("\n", " "))


def test_failure_classes_of_hand_made_episodes():
    from mee_jax.evaluation.diagnose import OUTCOMES, classify_episode

    rest = np.zeros((5, 3))
    lifted_then_kept = np.array([[0, 0, 0], [0, 0, 0.03], [0, 0, 0.1], [0.1, 0, 0.1], [0.2, 0, 0.1]])
    lifted_then_put_down = lifted_then_kept * [1, 1, 0] + [0, 0, 0.001]
    lifted_then_put_down[2:4, 2] = 0.1
    target = np.array([0.2, 0.03, 0.0])
    closed, open_ = np.ones(5), -np.ones(5)
    assert classify_episode(rest, target, open_, True) == OUTCOMES[0]
    assert classify_episode(rest, target, open_, False) == "never closed the gripper"
    assert classify_episode(rest + [0, 0, 0.049], target, closed, False) == "closed but never lifted"
    assert classify_episode(lifted_then_kept, target, closed, False) == "still holding at time-out"
    assert classify_episode(lifted_then_put_down, target, closed, False) == "released near the target, goal not met"
    assert classify_episode(lifted_then_put_down, target + [0.1, 0, 0], closed, False) == (
        "dropped or released elsewhere")
    assert classify_episode(lifted_then_put_down, None, closed, False) == "dropped or released elsewhere"


@pytest.mark.parametrize("flags, message", [
    (["--checkpoint", "RUN", "--replan-steps", "1", "--temporal-ensemble", "inf"],
     "argument --temporal-ensemble: must be a finite number, got inf"),
    (["--checkpoint", "RUN", "--replan-steps", "1", "--temporal-ensemble", "nan"],
     "argument --temporal-ensemble: must be a finite number, got nan"),
    (["--checkpoint", "RUN", "--videos", "-3"], "argument --videos: must be >= 0, got -3"),
    (["--policy", "expert", "--tasks-per-batch", "0"], "argument --tasks-per-batch: must be >= 1, got 0"),
    (["--policy", "expert", "--tasks-per-batch", "-2"], "argument --tasks-per-batch: must be >= 1, got -2"),
])
def test_eval_cli_refuses_bad_numbers_before_any_work(flags, message, capsys):
    from mee_jax.cli.evaluate import build_parser

    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(flags)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_chunk_execution_refuses_a_non_finite_ensemble():
    from mee_jax.evaluation.execution import ChunkExecution

    for bad in (float("inf"), float("nan"), -1.0):
        with pytest.raises(ValueError, match=f"temporal_ensemble must be finite and >= 0, got {bad}"):
            ChunkExecution(chunk=4, replan_steps=1, temporal_ensemble=bad)
