"""Rollouts under MuJoCo C physics (`envs.rollout_c`): against MJX on the same actions in every suite, the
scripted experts' success, determinism, and the recorded trajectory's layout.

MJX is the reference for the environment's meaning (the same initial state, the same actions through the same
JAX action-to-control code); the two engines differ in contact details and float precision (MJX float32, C
float64), so the states agree to `POSITION_TOLERANCE` over `HORIZON` control steps, not exactly. (MuJoCo C
itself is the reference of the batch physics: ``tests/test_physics_c.py``.)
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import experts, physics, rollout, rollout_c
from envs.evaluate import evaluate_suite, initial_state_batch

pytestmark = pytest.mark.slow  # each MJX rollout compiles for minutes on a small CPU; the C side for seconds

# The floating-gripper suites; the Bridge arm's engines and expert are tested in test_envs_bridge.py.
LIBERO_SUITES = ("spatial", "object", "goal", "long")
NUM_ENVS = 2
HORIZON = 8
# Largest gap between the engines over HORIZON control steps of random actions (metres for positions,
# axis-angle and quaternion components, metres or radians for joints): 1.3 mm measured in Spatial and Goal (the
# hand; the objects stayed untouched, equal in both); a wrong control, frame or timing gives centimetres from the
# first step on (an action moves the hand up to 2.5 cm).
POSITION_TOLERANCE = 5e-3


class ReplayPolicy(NamedTuple):
    """Plays fixed actions (T, N, 7): step t applies ``actions[t]`` whatever the state."""

    init: object
    step: object


def _replay(actions: jax.Array) -> ReplayPolicy:
    return ReplayPolicy(lambda num_envs: jnp.zeros((), jnp.int32), lambda t, state, rng: (t + 1, actions[t]))


@pytest.mark.parametrize("suite", LIBERO_SUITES)
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_mjx_and_c_agree_on_the_same_actions(suite):
    env = envs.make(suite, render=False)
    states = physics.initial_states(env, 1, NUM_ENVS, physics="mjx")
    actions = jnp.asarray(np.random.default_rng(0).uniform(-0.5, 0.5, (HORIZON, NUM_ENVS, 7)), jnp.float32)
    policy = _replay(actions)
    mjx_result = rollout.rollout(env, policy, states, HORIZON, jax.random.PRNGKey(0), record=True)
    c_result = rollout_c.rollout(env, policy, states, HORIZON, jax.random.PRNGKey(0), record=True)
    np.testing.assert_array_equal(c_result.trajectory["action"], mjx_result.trajectory["action"])
    for key in ("state", "object_state"):
        mjx_rows, c_rows = np.asarray(mjx_result.trajectory[key]), np.asarray(c_result.trajectory[key])
        np.testing.assert_array_equal(c_rows[:, 0], mjx_rows[:, 0])  # the same initial observation
        gap = np.abs(c_rows - mjx_rows).max()
        assert gap < POSITION_TOLERANCE, (key, gap)
    # The hand moved: the comparison is not of two resting scenes.
    moved = np.asarray(c_result.trajectory["state"])[:, -1, :3] - np.asarray(states.obs["state"])[:, :3]
    assert np.abs(moved).max() > 0.02


@pytest.mark.parametrize("suite", LIBERO_SUITES)
def test_experts_succeed_under_c_physics(suite):
    """Every task's expert succeeds from its first evaluation states (the 50-state rates:
    bench/results/rollouts_cpu.md)."""
    env = envs.make(suite, render=False)
    report = evaluate_suite(env, experts.expert_policy(env), trials=NUM_ENVS, physics="c")
    assert report["physics"] == "c"
    rates = [task["success_rate"] for task in report["tasks"]]
    assert min(rates) >= 0.95, rates


def test_c_rollouts_are_deterministic_whatever_the_threads():
    """The same states, policy and seed give the same episodes twice, and on one thread as on two (each
    environment has its own MjData); the recording has the MJX rollout's layout."""
    env = envs.make("spatial", image_size=8)
    states = initial_state_batch(env, 1, physics="c")
    policy = experts.expert_policy(env, noise_scale=0.2, timing_jitter=2)
    steps = 120
    runs = [rollout_c.rollout(env, policy, states, steps, jax.random.PRNGKey(3), record=True, threads=threads)
            for threads in (2, 2, 1)]
    for other in runs[1:]:
        np.testing.assert_array_equal(other.success, runs[0].success)
        np.testing.assert_array_equal(other.length, runs[0].length)
        for key, rows in runs[0].trajectory.items():
            np.testing.assert_array_equal(other.trajectory[key], rows, err_msg=key)
    result = runs[0]
    length, trajectory = np.asarray(result.length), result.trajectory
    assert np.asarray(result.success).mean() >= 0.9  # noisy expert, still mostly successful
    assert trajectory["image"].shape == (env.num_tasks, steps, 8, 8, 3)
    assert trajectory["image"].dtype == np.uint8 and trajectory["image"].std() > 0
    np.testing.assert_array_equal(np.asarray(trajectory["active"]).sum(axis=1), length)
    for row in np.flatnonzero(np.asarray(result.success)):  # after the end: the final state, repeated
        end = length[row]
        assert (trajectory["state"][row, end:] == trajectory["state"][row, -1]).all()
        assert trajectory["done"][row, end - 1] and not trajectory["done"][row, :end - 1].any()
    # After the last episode's end the loop stopped: zero actions (before it, a finished episode's rows hold what
    # the policy chose, as under MJX, and are never used).
    assert not trajectory["action"][:, length.max():].any()


def test_an_episode_under_c_does_not_depend_on_the_rest_of_the_batch():
    """The same environments rolled out alone and as the first half of a batch twice as large (as a population's
    member is) give the same episodes: each environment steps on its own MjData. Only the JAX side (the policy, the
    observations) may round float32 differently for another batch size: 3e-8 at most over these 80 steps."""
    env = envs.make("spatial", image_size=8, render=False)
    states = initial_state_batch(env, 1, physics="c")
    others = initial_state_batch(env, 1, seed=5, physics="c")
    doubled = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), states, others)
    policy = experts.expert_policy(env)
    alone = rollout_c.rollout(env, policy, states, 80, jax.random.PRNGKey(0), record=True)
    together = rollout_c.rollout(env, policy, doubled, 80, jax.random.PRNGKey(0), record=True)
    n = env.num_tasks
    np.testing.assert_array_equal(np.asarray(together.length)[:n], np.asarray(alone.length))
    np.testing.assert_allclose(together.trajectory["state"][:n], alone.trajectory["state"], rtol=0, atol=1e-6)
    assert np.abs(together.trajectory["state"][n:] - alone.trajectory["state"]).max() > 1e-2  # other layouts


def test_an_evaluation_counts_the_episodes_with_non_finite_actions():
    """A policy that gives NaN actions in one environment of two: the environment executes no-ops, the episode
    counts as one with invalid actions, under both engines' result alike (`RolloutResult.invalid_actions`)."""
    env = envs.make("spatial", render=False)
    actions = jnp.zeros((env.max_steps, env.num_tasks, 7)).at[:3, 0].set(jnp.nan)  # env 0: 3 NaN actions
    report = evaluate_suite(env, _replay(actions), trials=1, physics="c")
    assert report["invalid_action_episodes"] == 1
    states = initial_state_batch(env, 1, physics="c")
    result = rollout_c.rollout(env, _replay(actions), states, 5, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(result.invalid_actions), [3] + [0] * (env.num_tasks - 1))
