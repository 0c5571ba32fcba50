"""load_policy: a trained run as observations-in, actions-out, equal to the policy eval.py rolls out."""

import dataclasses

import jax
import numpy as np
import pytest

from mee_jax.data.loader import save_dataset_statistics
from mee_jax.data.rlds import write_dataset
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode
from mee_jax.evaluation.policy import CheckpointPolicy, load_run
from mee_jax.evaluation.report import execution_settings
from mee_jax.training.config import PRESETS
from mee_jax.training.loop import train

SIZE = 16
# Training the fixture's run and compiling the policy step take about a minute on 2 cores.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    episodes = [synthetic_episode(seed, num_steps=12, image_size=SIZE, task_id=seed % 3) for seed in range(4)]
    dataset = write_dataset(episodes, root=root, name="synthetic_16px", image_size=SIZE,
                            object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    save_dataset_statistics(dataset, episodes)
    config = dataclasses.replace(PRESETS["demo"], dataset_dir=str(dataset), observation="rgb", image_size=SIZE,
                                 batch_size=4, steps=3, log_every=1, checkpoint_every=3, eval_trials=0)
    return train(config, tmp_path_factory.mktemp("runs") / "run")


def _observations(steps: int, num_envs: int) -> list[dict]:
    rng = np.random.default_rng(0)
    return [{"image": rng.integers(0, 256, (num_envs, SIZE, SIZE, 3), dtype=np.uint8),
             "wrist_image": rng.integers(0, 256, (num_envs, SIZE, SIZE, 3), dtype=np.uint8),
             "state": rng.normal(size=(num_envs, 8)).astype(np.float32)} for _ in range(steps)]


def test_loaded_policy_acts_like_the_evaluation_policy_and_resets(run_dir):
    from mee_jax import load_policy

    instructions = ["put the block 0 on the plate", "put the block 2 on the plate"]
    policy = load_policy(run_dir)
    policy.reset(instructions)
    observations = _observations(5, 2)
    actions = [policy(obs) for obs in observations]
    # The reference: the evaluation policy, stepped by hand on the same observations with the same keys.
    run = load_run(run_dir)
    reference = CheckpointPolicy(run.policy, run.stats, run.tokenizer.encode(instructions), run.config.image_size,
                                 **execution_settings(run.config))
    carry = reference.initial_carry(run.params, 2)
    rng = jax.random.key(0)
    for obs, action in zip(observations, actions):
        rng, key = jax.random.split(rng)
        state = type("State", (), {"obs": obs, "info": {"task_id": np.arange(2)}})()
        carry, expected = reference.step(carry, state, key)
        np.testing.assert_allclose(action, np.asarray(expected), rtol=1e-5, atol=1e-6)
    assert actions[0].shape == (2, 7) and actions[0].dtype == np.float32
    # A new episode starts from an empty history: its first action is the first action of a fresh policy.
    policy.reset(instructions)
    fresh = load_policy(run_dir)
    fresh.reset(instructions)
    np.testing.assert_allclose(policy(observations[3]), fresh(observations[3]), rtol=1e-6)


def test_loaded_policy_refuses_bad_calls(run_dir):
    from mee_jax import load_policy

    policy = load_policy(run_dir)
    with pytest.raises(RuntimeError, match="reset"):
        policy(_observations(1, 2)[0])
    policy.reset(["put the block 0 on the plate"] * 2)
    with pytest.raises(KeyError, match="wrist_image"):
        policy({key: value for key, value in _observations(1, 2)[0].items() if key != "wrist_image"})
    with pytest.raises(ValueError, match="batch of 3"):
        policy(_observations(1, 3)[0])
    with pytest.raises(ValueError, match="instructions"):
        policy.reset("put the block 0 on the plate")
