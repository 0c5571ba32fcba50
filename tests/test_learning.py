"""Behaviour cloning learns, and low-dimensional runs never render: training on a synthetic low-dim dataset whose
actions are a fixed function of the object state drives the held-out error far below a constant predictor's,
and the low-dim paths (dataset build, evaluation) build their environments without cameras."""

import dataclasses
import json

import numpy as np
import pytest

from mee_jax.batch import ACTION_DIM
from mee_jax.data import build
from mee_jax.data.loader import save_dataset_statistics
from mee_jax.data.rlds import write_dataset
from mee_jax.data.stats import NormalizationStats, normalize_actions
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode
from mee_jax.evaluation import report
from mee_jax.training.config import PRESETS
from mee_jax.training.loop import train
from mee_jax.training.metrics import read_metrics

# Only the first two object-state entries matter (80 demos pin a 2-D function down; 12-D would need far more).
MIXING = np.zeros((SYNTHETIC_OBJECT_STATE_DIM, ACTION_DIM - 1))
MIXING[:2] = np.random.default_rng(7).normal(size=(2, ACTION_DIM - 1)) / 2


def _learnable_episode(seed: int, split: str):
    """A camera-less episode whose objects stay where they were placed and whose every action is
    tanh(object_state @ MIXING), gripper = sign of its first entry: a fixed function of what a low-dim policy
    observes (held constant, so that the future actions of a chunk are as predictable as the first)."""
    episode = synthetic_episode(seed, num_steps=10, image_size=0, task_id=seed % 2, split=split)
    episode = dataclasses.replace(episode, object_state=np.repeat(episode.object_state[:1], 10, axis=0))
    motion = np.tanh(episode.object_state @ MIXING)
    gripper = np.where(episode.object_state[:, :1] >= 0, 1.0, -1.0)
    return dataclasses.replace(episode, action=np.concatenate([motion, gripper], axis=1).astype(np.float32))


@pytest.fixture(scope="module")
def learnable_dataset(tmp_path_factory):
    episodes = [_learnable_episode(seed, "train") for seed in range(80)]
    episodes += [_learnable_episode(seed, "validation") for seed in range(100, 108)]
    directory = write_dataset(episodes, root=tmp_path_factory.mktemp("datasets"), name="learnable_lowdim",
                              image_size=0, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    save_dataset_statistics(directory, [e for e in episodes if e.split == "train"])
    return directory, episodes


@pytest.mark.slow
def test_low_dim_training_beats_a_constant_predictor_on_held_out_demos(learnable_dataset, tmp_path):
    directory, episodes = learnable_dataset
    config = PRESETS["demo"].override({
        "dataset_dir": str(directory), "observation": "low_dim", "model_preset": "tiny", "objective.loss": "mse",
        "batch_size": 32, "steps": 600, "log_every": 100, "validate_every": 600, "checkpoint_every": 600,
        "eval_trials": 0})
    run_dir = train(config, tmp_path / "run")
    held_out = [row for row in read_metrics(run_dir / "metrics.jsonl") if "val_mse" in row][-1]["val_mse"]

    # The constant predictor: the mean normalised training action, scored on the held-out actions (NumPy).
    stats = NormalizationStats.load(directory / "normalization.json")
    train_actions = normalize_actions(np.concatenate([e.action for e in episodes if e.split == "train"]), stats)
    test_actions = normalize_actions(np.concatenate([e.action for e in episodes if e.split == "validation"]), stats)
    constant = float(np.mean((test_actions - train_actions.mean(axis=0)) ** 2))
    assert held_out < 0.3 * constant, (held_out, constant)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final"]["val_mse"] == pytest.approx(held_out)


def test_low_dim_dataset_build_makes_its_env_without_cameras(monkeypatch, tmp_path):
    import envs

    made = []

    def refuse_to_build(*args, **kwargs):  # record the request, then stop before any simulation
        made.append(kwargs)
        raise RuntimeError("stop")

    monkeypatch.setattr(envs, "make", refuse_to_build)
    with pytest.raises(RuntimeError, match="stop"):
        build.build_dataset(build.BuildConfig(suite="spatial", demos_per_task=2, cameras=False), tmp_path)
    assert made == [{"image_size": 64, "render": False, "training_tasks": True}]
    assert build.BuildConfig(suite="spatial", demos_per_task=2, cameras=False).name == "spatial_lowdim"


@pytest.mark.slow
def test_low_dim_evaluation_makes_its_env_without_cameras_but_videos_render(monkeypatch, learnable_dataset, tmp_path):
    directory, _ = learnable_dataset
    config = PRESETS["demo"].override({
        "dataset_dir": str(directory), "observation": "low_dim", "model_preset": "tiny", "objective.loss": "mse",
        "batch_size": 8, "steps": 1, "log_every": 1, "validate_every": 0, "checkpoint_every": 1, "eval_trials": 0})
    run = train(config, tmp_path / "run")
    import envs

    made = []
    monkeypatch.setattr(envs, "make", lambda suite, **kwargs: made.append(kwargs) or (_ for _ in ()).throw(
        RuntimeError("stop")))
    for call in (lambda: report.evaluate_run(run, suites=["spatial"], trials=1),
                 lambda: report.record_run_videos(run, suites=["spatial"], videos=1),
                 lambda: report.record_run_videos(run, suites=["spatial"], videos=1, image_size=96)):
        with pytest.raises(RuntimeError, match="stop"):
            call()
    assert [kwargs["render"] for kwargs in made] == [False, True, True]
    # The policy does not look at the cameras, so its videos may be rendered larger than its dataset's 32 px.
    assert [kwargs["image_size"] for kwargs in made] == [config.image_size, config.image_size, 96]
    with pytest.raises(ValueError, match="no cameras to corrupt"):
        report.evaluate_run(run, suites=["spatial"], trials=1, image_noise="gaussian")


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_env_without_rendering_has_no_image_keys_and_never_calls_the_renderer(monkeypatch):
    import jax

    import envs
    from envs import camera

    monkeypatch.setattr(camera, "render", lambda *args, **kwargs: (_ for _ in ()).throw(AssertionError("rendered")))
    env = envs.make("spatial", image_size=16, render=False)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0), 3)  # compiled: MJX op by op takes minutes on a small CPU
    assert set(state.obs) == {"state", "object_state"}
    assert state.obs["object_state"].shape == (env.object_state_dim,) == (2 * 7 + 5 * 3,)
    layout = dict(env.object_state_layout)
    assert list(layout)[:2] == ["bowl_target/position", "bowl_target/quaternion"]
    # The object state is the MuJoCo state: the target bowl's position and (w >= 0) orientation, the plate's place.
    data = state.data
    np.testing.assert_allclose(state.obs["object_state"][:3], data.xpos[env.tables.objects.body[0]], atol=1e-6)
    quaternion = np.asarray(data.xquat[env.tables.objects.body[0]])
    np.testing.assert_allclose(state.obs["object_state"][3:7], quaternion * np.sign(quaternion[0]), atol=1e-6)
    np.testing.assert_allclose(state.obs["object_state"][14:17], data.mocap_pos[env.tables.fixture_mocap[0]],
                               atol=1e-6)


def test_held_out_errors_per_dimension_and_phase_by_hand():
    from types import SimpleNamespace

    import jax.numpy as jnp

    from mee_jax.training.validation import held_out_errors

    # Two windows, K = 2, D = 7; the policy predicts zeros. Window 0 is holding (gripper +1), window 1 free (-1),
    # and window 1's second chunk step is past the episode end (masked).
    actions = np.zeros((2, 1, 2, 7), np.float32)
    actions[0, 0, :, :] = [1, 0, 0, 0, 0, 0, 1]
    actions[1, 0, :, :] = [0, 2, 0, 0, 0, 0, -1]
    mask = np.array([[[True, True]], [[True, False]]])
    policy = SimpleNamespace(act=lambda params, batch, rng: jnp.zeros((2, 2, 7)))
    result = held_out_errors(policy, None, [{"actions": actions, "action_mask": mask}])
    # Kept chunk steps: 3. Per dim: x (1 + 1 + 0) / 3, y (0 + 0 + 4) / 3, gripper (1 + 1 + 1) / 3.
    assert result["val_mse_x"] == pytest.approx(2 / 3) and result["val_mse_y"] == pytest.approx(4 / 3)
    assert result["val_mse_gripper"] == pytest.approx(1.0) and result["val_mse_z"] == 0.0
    assert result["val_mse"] == pytest.approx((2 / 3 + 4 / 3 + 1) / 7)
    assert result["val_mse_holding"] == pytest.approx((2 + 2) / (2 * 7))  # window 0: x 1 + gripper 1, twice
    assert result["val_mse_free"] == pytest.approx((4 + 1) / 7)  # window 1's one kept step: y 4 + gripper 1


def test_held_out_entropy_is_the_renyi_entropy_of_the_kept_error_vectors_at_the_fixed_bandwidth():
    from types import SimpleNamespace

    import jax.numpy as jnp

    from mee_jax.training.validation import ENTROPY_SIGMA, held_out_errors

    actions = np.zeros((2, 1, 2, 7), np.float32)
    actions[0, 0, :, :] = [1, 0, 0, 0, 0, 0, 1]
    actions[1, 0, :, :] = [0, 2, 0, 0, 0, 0, -1]
    mask = np.array([[[True, True]], [[True, False]]])  # window 1's second step is dropped, whatever it holds
    actions[1, 0, 1, :] = 1e6
    policy = SimpleNamespace(act=lambda params, batch, rng: jnp.zeros((2, 2, 7)))
    vectors = []
    result = held_out_errors(policy, None, [{"actions": actions, "action_mask": mask}], vectors_out=vectors)
    kept = -np.array([[1, 0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 0, 0, 1], [0, 2, 0, 0, 0, 0, -1]], np.float64)
    np.testing.assert_array_equal(vectors[0], kept)
    # H2 = -log( 1/N^2 sum_ij N(e_i - e_j; 0, 2 sigma^2 I) ), the D-dim Gaussian density, in float64.
    variance, dims = 2 * ENTROPY_SIGMA**2, kept.shape[1]
    squared = ((kept[:, None] - kept[None]) ** 2).sum(-1)
    density = np.exp(-squared / (2 * variance)) / (2 * np.pi * variance) ** (dims / 2)
    assert result["val_entropy"] == pytest.approx(-np.log(density.mean()), rel=1e-5)
