"""Chunk execution at evaluation (open loop, temporal ensembling, gripper sign), driven through
``CheckpointPolicy.step`` with a fake policy whose chunks say when they were predicted."""

import math
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mee_jax.batch import CAMERA_KEYS
from mee_jax.data.stats import NormalizationStats
from mee_jax.evaluation.execution import ChunkExecution, binarized_gripper, ensemble_weights
from mee_jax.evaluation.policy import CheckpointPolicy
from mee_jax.evaluation.report import execution_settings
from mee_jax.training.config import TrainConfig

K, D, N, IMAGE = 4, 7, 2, 4


class FakePolicy:
    """Chunks that encode (call time t, position j): env 0 gets 0.1·t + 0.01·j in every dimension, env 1 the
    negation minus 0.05. The time is read from the observation (proprioception dimension 0 of the last
    history step), and every call at run time is recorded in ``calls``."""

    history, chunk = 2, K
    config = types.SimpleNamespace(observation="rgb", object_state_dim=0, cameras=CAMERA_KEYS)

    def __init__(self):
        self.calls = []

    def act(self, params, observation, rng):
        t = observation["state"][:, -1, 0]  # (N,)
        jax.debug.callback(lambda time: self.calls.append(int(time[0])), t)
        value = 0.1 * t[:, None] + 0.01 * jnp.arange(K)[None, :]  # (N, K)
        value = jnp.stack([value[0], -value[1] - 0.05])
        return jnp.broadcast_to(value[:, :, None], (N, K, D))


def stats(half_range: float = 1.0, center: float = 0.0) -> NormalizationStats:
    """Identity normalisation by default; ``half_range``/``center`` scale and shift the actions."""
    return NormalizationStats(
        state_mean=np.zeros(8, np.float32), state_std=np.ones(8, np.float32),
        action_center=np.full(D, center, np.float32), action_half_range=np.full(D, half_range, np.float32),
        action_q01=-np.ones(D, np.float32), action_q99=np.ones(D, np.float32),
        action_passthrough=np.zeros(D, bool),
    )


class FakeState(NamedTuple):  # the fields of envs.core.State that CheckpointPolicy reads (a pytree)
    obs: dict
    info: dict


def env_state(t: int) -> FakeState:
    """The rollout state at step t: blank cameras, proprioception dimension 0 = t, task 0."""
    state = np.zeros((N, 8), np.float32)
    state[:, 0] = t
    obs = {"image": jnp.zeros((N, IMAGE, IMAGE, 3), jnp.uint8), "wrist_image": jnp.zeros((N, IMAGE, IMAGE, 3),
           jnp.uint8), "state": jnp.asarray(state)}
    return FakeState(obs, {"task_id": jnp.zeros((N,), jnp.int32)})


def run(steps: int, policy: FakePolicy | None = None, action_stats: NormalizationStats | None = None,
        **execution) -> np.ndarray:
    """The (steps, N, D) actions CheckpointPolicy executes in an episode, its step jitted as in a rollout."""
    fake = policy or FakePolicy()
    checkpoint_policy = CheckpointPolicy(fake, action_stats or stats(), np.zeros((1, 3), np.int32), IMAGE,
                                         **execution)
    carry = checkpoint_policy.initial_carry(None, N)
    step = jax.jit(checkpoint_policy.step)
    actions = []
    for t in range(steps):
        carry, action = step(carry, env_state(t), jax.random.key(t))
        actions.append(np.asarray(action))
    jax.effects_barrier()
    return np.stack(actions)


def env0(actions: np.ndarray) -> np.ndarray:
    """Env 0's first action dimension over time (every dimension is equal)."""
    assert np.all(actions == actions[:, :, :1])
    return actions[:, 0, 0]


def test_closed_loop_executes_the_first_action_of_every_new_chunk():
    np.testing.assert_allclose(env0(run(6)), [0.0, 0.1, 0.2, 0.3, 0.4, 0.5], atol=1e-6)


@pytest.mark.parametrize("replan,expected", [
    (3, [0.0, 0.01, 0.02, 0.3, 0.31, 0.32, 0.6, 0.61]),
    (K, [0.0, 0.01, 0.02, 0.03, 0.4, 0.41, 0.42, 0.43]),
])
def test_replanning_executes_chunks_open_loop_and_skips_the_policy_in_between(replan, expected):
    fake = FakePolicy()
    actions = run(8, fake, replan_steps=replan)
    np.testing.assert_allclose(env0(actions), expected, atol=1e-6)
    # The same actions as predicting at every step and executing action t % k of the chunk from t - t % k.
    every_step = [0.1 * (t - t % replan) + 0.01 * (t % replan) for t in range(8)]
    np.testing.assert_allclose(env0(actions), every_step, atol=1e-6)
    np.testing.assert_allclose(actions[:, 1, 0], -np.asarray(expected) - 0.05, atol=1e-6)  # per env
    assert fake.calls == list(range(0, 8, replan))  # the policy ran only at the chunk starts


def test_ensemble_weights_match_hand_arithmetic():
    steps = jnp.array([0, 1, 2, 5])
    plain = np.asarray(ensemble_weights(steps, K, 0.0))  # m = 0: the plain mean of the chunks that exist
    expected = [[1, 0, 0, 0], [1 / 2, 1 / 2, 0, 0], [1 / 3, 1 / 3, 1 / 3, 0], [1 / 4] * 4]
    np.testing.assert_allclose(plain, expected, rtol=1e-6)
    # m = 0.5, ages 0 (newest) .. 3: weight exp(-0.5 i) with i = 0 for the oldest chunk that exists.
    a, b, c = math.exp(-0.5), math.exp(-1.0), math.exp(-1.5)
    expected = [
        [1, 0, 0, 0],
        [a / (1 + a), 1 / (1 + a), 0, 0],
        [b / (1 + a + b), a / (1 + a + b), 1 / (1 + a + b), 0],
        [c / (1 + a + b + c), b / (1 + a + b + c), a / (1 + a + b + c), 1 / (1 + a + b + c)],
    ]
    np.testing.assert_allclose(np.asarray(ensemble_weights(steps, K, 0.5)), expected, rtol=1e-6)


def test_temporal_ensembling_averages_every_chunk_covering_the_step():
    a, b, c = math.exp(-0.5), math.exp(-1.0), math.exp(-1.5)
    # Step t's predictions, oldest first: the chunk from t - i says 0.1·(t - i) + 0.01·i for t.
    expected = [
        0.0,
        (1 * 0.01 + a * 0.1) / (1 + a),
        (1 * 0.02 + a * 0.11 + b * 0.2) / (1 + a + b),
        (1 * 0.03 + a * 0.12 + b * 0.21 + c * 0.3) / (1 + a + b + c),
        (1 * 0.13 + a * 0.22 + b * 0.31 + c * 0.4) / (1 + a + b + c),  # the chunk from step 0 ends at step 3
    ]
    np.testing.assert_allclose(env0(run(5, temporal_ensemble=0.5)), expected, rtol=1e-5)


def test_binarized_gripper_is_the_sign_of_the_last_dimension():
    actions = jnp.array([[0.5, -0.2], [0.5, 0.0], [0.5, 0.3]])
    expected = [[0.5, -1.0], [0.5, 1.0], [0.5, 1.0]]
    np.testing.assert_array_equal(np.asarray(binarized_gripper(actions)), expected)


def test_binarize_gripper_in_the_policy():
    actions = run(3, binarize_gripper=True)
    np.testing.assert_allclose(actions[:, 0, :-1], [[0.0] * 6, [0.1] * 6, [0.2] * 6], atol=1e-6)
    np.testing.assert_array_equal(actions[:, :, -1], [[1, -1], [1, -1], [1, -1]])


def test_actions_are_unnormalised_then_clipped():
    # Env action = 10·x + 0.05: 0.05, 1.05 -> 1 at steps 0 and 1 for env 0; -0.45, -1.45 -> -1 for env 1.
    actions = run(2, action_stats=stats(half_range=10.0, center=0.05))
    np.testing.assert_allclose(actions[:, :, 0], [[0.05, -0.45], [1.0, -1.0]], atol=1e-6)


def test_invalid_execution_settings_are_refused():
    with pytest.raises(ValueError, match="replan_steps 5 .*K=4"):
        ChunkExecution(K, replan_steps=5)
    with pytest.raises(ValueError, match="temporal_ensemble 0.1 needs replan_steps 1, got 2"):
        CheckpointPolicy(FakePolicy(), stats(), np.zeros((1, 3), np.int32), IMAGE, replan_steps=2,
                         temporal_ensemble=0.1)


def test_execution_settings_default_to_the_run_config():
    config = TrainConfig(replan_steps=3, binarize_gripper=True)
    adaptive = {"adaptive_ensemble": 0, "adaptive_alpha": 0.1}
    expected = {"binarize_gripper": True, "replan_steps": 3, "temporal_ensemble": 0.0, **adaptive}
    assert execution_settings(config) == expected
    overridden = execution_settings(config, {"replan_steps": 1, "temporal_ensemble": 0.2})
    assert overridden == {"binarize_gripper": True, "replan_steps": 1, "temporal_ensemble": 0.2, **adaptive}
    with pytest.raises(ValueError, match="replan"):
        execution_settings(config, {"replan": 2})


def _simpler_adaptive_reference(chunks: np.ndarray, horizon: int, alpha: float) -> np.ndarray:
    """SimplerEnv's adaptive ensembler, one environment, as a loop over a history of at most ``horizon`` chunks
    (oldest first): (T, K, D) chunk predicted at each step -> (T, D) executed actions."""
    history, actions = [], []
    for chunk in chunks:
        history = (history + [chunk])[-horizon:]
        count = len(history)
        predictions = np.stack([past[count - 1 - i] for i, past in enumerate(history)])  # oldest first
        newest = predictions[-1]
        cosine = predictions @ newest / (np.linalg.norm(predictions, axis=1) * np.linalg.norm(newest) + 1e-7)
        weights = np.exp(alpha * cosine)
        actions.append((weights[:, None] * predictions).sum(0) / weights.sum())
    return np.stack(actions)


def test_adaptive_ensembling_matches_simplerenvs_ensembler():
    horizon, alpha, steps, chunk = 3, 0.7, 6, 4
    rng = np.random.default_rng(0)
    chunks = rng.uniform(-0.9, 0.9, (steps, N, chunk, D)).astype(np.float32)
    execution = ChunkExecution(chunk, adaptive_ensemble=horizon, adaptive_alpha=alpha)
    carry = execution.initial_carry(N, D)
    executed = []
    for t in range(steps):
        carry, action = execution.step(carry, lambda t=t: jnp.asarray(chunks[t]))
        executed.append(np.asarray(action))
    executed = np.stack(executed, axis=1)  # (N, T, D)
    for env in range(N):
        np.testing.assert_allclose(executed[env], _simpler_adaptive_reference(chunks[:, env], horizon, alpha),
                                   rtol=1e-5, atol=1e-6)
    # The weights differ from a plain mean: the check above could not pass with equal weights.
    plain = np.mean([chunks[steps - 1 - a, 0, a] for a in range(horizon)], axis=0)
    assert not np.allclose(executed[0, -1], plain, atol=1e-4)


def test_adaptive_ensembling_settings_are_checked():
    with pytest.raises(ValueError, match="adaptive_ensemble 5 must be in"):
        ChunkExecution(4, adaptive_ensemble=5)
    with pytest.raises(ValueError, match="adaptive_ensemble 3 needs replan_steps 1"):
        ChunkExecution(4, replan_steps=2, adaptive_ensemble=3)
