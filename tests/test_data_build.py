"""The builder on a stand-in env with the planned ``envs`` API (the MJX suites are tested in their own
files)."""

import hashlib
import json
import types
from typing import ClassVar, NamedTuple

import jax
import numpy as np
import pytest

from mee_jax.data import build, rlds
from mee_jax.data.checks import check_dataset_matches, describe_dataset
from mee_jax.data.loader import TOKENIZER_FILENAME, load_training_data
from mee_jax.data.stats import STATS_FILENAME


class _Data(NamedTuple):
    qpos: np.ndarray
    qvel: np.ndarray


class _State(NamedTuple):
    data: _Data


class _FakeEnv:
    instructions = ("pick up the cup", "open the drawer")
    max_steps = 6
    object_state_dim = 3
    camera_names: ClassVar[dict[str, str]] = {"image": "agentview", "wrist_image": "wrist"}

    def initial_states(self, task_id, num, seed):
        """qpos = (success marker, initial-state index, random); success iff the marker > 0.3."""
        index = np.arange(num)
        rng = np.random.default_rng([seed, task_id])
        qpos = np.stack([(7 * index + 3 * task_id + seed) % 10 / 10, index, rng.uniform(size=num)], axis=1)
        return _State(_Data(qpos, rng.uniform(size=(num, 2))))


def _fake_rollout(env, policy, states, max_steps, rng, record=True):
    """Succeeds when qpos[0] > 0.3; 3 + index % 4 steps, the second a no-op; noise from ``rng``."""
    qpos = np.asarray(states.data.qpos)
    batch = len(qpos)
    length = 3 + qpos[:, 1].astype(int) % 4
    noise = np.asarray(jax.random.uniform(rng, (batch, max_steps, 7)))
    action = 0.1 + 0.1 * noise + qpos[:, :1, None]
    action[:, :, -1] = 1.0
    action[:, 1, :-1] = 0.0  # a no-op: no motion, gripper repeated
    image = (np.arange(max_steps)[None, :, None, None, None] + 10 * qpos[:, None, None, None, :1]).astype(
        np.uint8
    )
    image = np.broadcast_to(image, (batch, max_steps, 8, 8, 3))
    return types.SimpleNamespace(
        success=qpos[:, 0] > 0.3,
        length=length,
        trajectory={
            "image": image,
            "wrist_image": 255 - image,
            "state": noise[..., :1].repeat(8, -1),
            "object_state": noise[..., :3],
            "action": action,
        },
    )


def _expert(env, noise_scale, timing_jitter):
    return (noise_scale, timing_jitter)


def _build(out, **changes):
    settings = {
        "suite": "fake",
        "demos_per_task": 3,
        "image_size": 8,
        "rollout_batch": 2,
        "seed": 0,
        **changes,
    }
    config = build.BuildConfig(**settings)
    return build.build_dataset(config, out, env=_FakeEnv(), expert_policy=_expert, rollout=_fake_rollout)


def _expected_successes(task_id, num=6, seed=0):
    qpos = _FakeEnv().initial_states(task_id, num, seed).data.qpos
    return [index for index in range(num) if qpos[index, 0] > 0.3]


def test_keeps_the_first_successes_and_counts_the_failures(tmp_path):
    dataset_dir, counts = _build(tmp_path)
    episodes = rlds.read_episodes(dataset_dir)
    expected = [(task, index) for task in (0, 1) for index in _expected_successes(task)[:3]]
    assert [(e.task_id, int(e.metadata["initial_state_index"])) for e in episodes] == expected
    assert counts.kept == 6
    # task 0 succeeds from initial states 1, 2, 4 (0, 3 fail); task 1 from 2, 3, 5 (0, 1, 4 fail)
    assert expected == [(0, 1), (0, 2), (0, 4), (1, 2), (1, 3), (1, 5)]
    assert counts.failed == 5
    first = episodes[0]
    assert first.instruction == "pick up the cup" and first.metadata["suite"] == "fake"
    assert first.num_steps == 3 + first.metadata["initial_state_index"] % 4
    assert first.reward.tolist() == [0.0] * (first.num_steps - 1) + [1.0]
    qpos = _FakeEnv().initial_states(0, 6, 0).data.qpos[first.metadata["initial_state_index"]]
    np.testing.assert_array_equal(first.metadata["initial_qpos"], qpos)
    assert (dataset_dir / STATS_FILENAME).exists() and (dataset_dir / TOKENIZER_FILENAME).exists()


@pytest.mark.parametrize("physics", ["mjx", "c"])
def test_every_episode_records_the_physics_engine(tmp_path, physics):
    dataset_dir, _ = _build(tmp_path, physics=physics)
    assert {episode.metadata["physics"] for episode in rlds.read_episodes(dataset_dir)} == {physics}


def test_noop_filter_drops_the_noop_step_and_records_kept_steps(tmp_path):
    dataset_dir, counts = _build(tmp_path, filter_noops=True)
    episodes = rlds.read_episodes(dataset_dir)
    assert counts.noop_steps_dropped == 6
    for episode in episodes:
        n = 3 + episode.metadata["initial_state_index"] % 4
        kept = [0] + list(range(2, n))
        np.testing.assert_array_equal(episode.metadata["kept_step_indices"], kept)
        np.testing.assert_array_equal(episode.image[:, 0, 0, 0] - episode.image[0, 0, 0, 0], kept)


def test_noop_rule():
    actions = np.zeros((4, 7), np.float32)
    actions[:, -1] = [-1, -1, 1, 1]
    actions[3, 0] = 0.5
    np.testing.assert_array_equal(build.noop_steps(actions), [True, True, False, False])


def test_identical_arguments_give_identical_files(tmp_path):
    first, _ = _build(tmp_path / "a")
    second, _ = _build(tmp_path / "b")
    digests = [
        {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir())}
        for d in (first, second)
    ]
    assert digests[0] == digests[1]
    assert set(digests[0]) >= {"dataset_info.json", "features.json", STATS_FILENAME, TOKENIZER_FILENAME}
    third, _ = _build(tmp_path / "c", seed=1)
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(third.iterdir())} != digests[0]


def test_too_few_successes_is_an_error(tmp_path):
    with pytest.raises(
        rlds.DatasetError,
        match=r"dataset 'fake_8px': task \d \('.*'\) gave \d successful episodes out of 4 attempts",
    ):
        _build(tmp_path, attempts_factor=4 / 3)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"demos_per_task": 0}, "demos_per_task must be an integer >= 1, got 0"),
        ({"demos_per_task": -2}, "demos_per_task must be an integer >= 1, got -2"),
        ({"rollout_batch": 0}, "rollout_batch must be an integer >= 1, got 0"),
        ({"image_size": 0}, "image_size must be an integer >= 1, got 0"),
        ({"seed": -1}, "seed must be an integer >= 0, got -1"),
        ({"expert_timing_jitter": -1}, "expert_timing_jitter must be an integer >= 0, got -1"),
        ({"attempts_factor": 0.5}, "attempts_factor must be finite and >= 1, got 0.5"),
        ({"attempts_factor": float("nan")}, "attempts_factor must be finite and >= 1, got nan"),
        ({"expert_noise_scale": -0.1}, "expert_noise_scale must be finite and >= 0, got -0.1"),
        ({"validation_fraction": 1.0}, r"validation_fraction must be in \[0, 1\), got 1.0"),
        ({"physics": "bullet"}, r"physics must be one of \('mjx', 'c'\), got 'bullet'"),
    ],
)
def test_non_positive_counts_are_refused_naming_the_value(tmp_path, changes, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        _build(tmp_path, **changes)
    assert not any(tmp_path.iterdir())  # refused before anything was written


class _OneCameraEnv(_FakeEnv):
    """Bridge's observation: the third-person camera as ``image``, no wrist camera."""

    camera_names: ClassVar[dict[str, str]] = {"image": "third_person"}


def _one_camera_rollout(env, policy, states, max_steps, rng, record=True):
    """The stand-in rollout, recording only the camera the environment has."""
    result = _fake_rollout(env, policy, states, max_steps, rng, record)
    del result.trajectory["wrist_image"]
    return result


def test_a_one_camera_environment_builds_a_dataset_of_that_camera_only(tmp_path):
    config = build.BuildConfig(suite="fake", demos_per_task=3, image_size=8, rollout_batch=2, seed=0)
    dataset_dir, counts = build.build_dataset(config, tmp_path, env=_OneCameraEnv(), expert_policy=_expert,
                                              rollout=_one_camera_rollout)
    assert counts.kept == 6
    features = json.loads((dataset_dir / "features.json").read_text())
    steps = features["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]
    assert sorted(steps["observation"]["featuresDict"]["features"]) == ["image", "object_state", "state"]
    episodes = rlds.read_episodes(dataset_dir)
    for episode in episodes:  # the frames the rollout recorded, step for step
        assert episode.wrist_image is None
        n = 3 + episode.metadata["initial_state_index"] % 4
        marker = 10 * episode.metadata["initial_qpos"][0]
        np.testing.assert_array_equal(episode.image[:, 0, 0, 0], (np.arange(n) + marker).astype(np.uint8))
    assert describe_dataset(dataset_dir)["cameras"] == ["image"]
    batch = next(iter(load_training_data(dataset_dir, batch_size=4, history=2, chunk=3).loader))
    assert "wrist_image" not in batch and batch["image"].shape == (4, 2, 8, 8, 3)
    # It feeds the camera runs of Bridge, whose one camera it is, and no suite with a wrist camera.
    check_dataset_matches(dataset_dir, suite="bridge", image_size=8, needs_cameras=True)
    with pytest.raises(ValueError, match=r"has no 'steps/observation/wrist_image' camera, but the run's observation "
                                         r"needs cameras .*those of suite 'spatial': image, wrist_image"):
        check_dataset_matches(dataset_dir, suite="spatial", image_size=8, needs_cameras=True)


def test_a_low_dim_build_needs_no_image_size():
    build.BuildConfig(suite="fake", demos_per_task=1, image_size=0, cameras=False)


def test_the_cli_refuses_a_bad_count_in_one_line_naming_the_flag(tmp_path, capsys):
    with pytest.raises(SystemExit) as raised:
        build.main(["--suite", "spatial", "--demos-per-task", "0", "--out", str(tmp_path)])
    assert raised.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1].endswith(
        ": error: --demos-per-task must be an integer >= 1, got 0")
    assert not any(tmp_path.iterdir())


def _files(directory):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.iterdir())}


@pytest.mark.parametrize("lost", [(STATS_FILENAME, TOKENIZER_FILENAME), (TOKENIZER_FILENAME,)])
def test_a_build_killed_before_the_statistics_is_completed_by_the_next_build(tmp_path, monkeypatch, lost):
    reference, _ = _build(tmp_path / "reference")
    real_save = build.save_dataset_statistics

    def killed(dataset_dir, episodes):  # TFDS has finalised the dataset; the statistics die half-written
        if STATS_FILENAME not in lost:
            real_save(dataset_dir, episodes)
            (dataset_dir / TOKENIZER_FILENAME).unlink()
        raise KeyboardInterrupt

    monkeypatch.setattr(build, "save_dataset_statistics", killed)
    with pytest.raises(KeyboardInterrupt):
        _build(tmp_path / "killed")
    dataset_dir = tmp_path / "killed" / "fake_8px" / rlds.VERSION
    assert (dataset_dir / "dataset_info.json").exists() and not (dataset_dir / TOKENIZER_FILENAME).exists()
    monkeypatch.setattr(build, "save_dataset_statistics", real_save)

    completed, counts = _build(tmp_path / "killed")  # what train.py's dataset_dir_for calls
    assert completed == dataset_dir and counts.kept == 6
    assert _files(completed) == _files(reference)  # the statistics an uninterrupted build writes


def test_completing_a_dataset_built_with_other_settings_is_refused(tmp_path):
    dataset_dir, _ = _build(tmp_path)
    (dataset_dir / TOKENIZER_FILENAME).unlink()
    with pytest.raises(rlds.DatasetError, match=f"^{dataset_dir} lacks its statistics and was built with seed 0, "
                                                 "not 1: remove that directory to rebuild it$"):
        _build(tmp_path, seed=1)
    with pytest.raises(rlds.DatasetError, match=r"holds 3 demos of task 0 \(1 held out\), not 2 \(1 held out\)"):
        _build(tmp_path, demos_per_task=2)
    assert not (dataset_dir / TOKENIZER_FILENAME).exists()


def test_a_complete_dataset_is_not_overwritten_and_the_advice_names_no_missing_flag(tmp_path):
    dataset_dir, _ = _build(tmp_path)
    with pytest.raises(FileExistsError) as raised:
        _build(tmp_path)
    assert str(raised.value) == (f"dataset 'fake_8px' already exists at {dataset_dir}; remove that directory "
                                 "to write it again")
