"""The suites as brax environments (`envs.brax_env`): registry, sizes, reward/done semantics, and brax's own
wrappers (Vmap + Episode + AutoReset) and ``generate_unroll`` driving the spatial suite.

The fast tests build envs (MuJoCo models, no XLA programs) and evaluate `transition` on hand-made states. The
slow unroll compiles one program (reset + 12 wrapped steps of 4 envs, ~1 min on a CPU); the
domain-randomisation test only traces (``jax.eval_shape``), it compiles nothing.
"""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax import envs as brax_envs
from brax.envs.wrappers import training
from brax.training import acting

from envs.brax_env import BraxSuiteEnv, raw_key_data, transition, wrap
from envs.core import State as SuiteState

# 8 proprioception + free objects · 7 (position, quaternion) + fixtures · 3 + articulations · 1
# + the one-hot task id.
OBSERVATION_SIZES = {
    "spatial": 8 + 2 * 7 + 5 * 3 + 0 + 10,  # 2 bowls; plate, ramekin, cookie box, stove, cabinet
    "object": 8 + 10 * 7 + 1 * 3 + 0 + 10,  # 10 groceries; the basket
    "goal": 8 + 4 * 7 + 3 * 3 + 4 + 10,  # 3 drawers and the stove knob
    "long": 8 + 10 * 7 + 6 * 3 + 5 + 10,  # the knob, 3 drawers, the microwave door
}
EPISODE_LENGTH, NUM_ENVS, UNROLL = 5, 4, 12


@pytest.fixture(scope="module")
def spatial() -> BraxSuiteEnv:
    return brax_envs.get_environment("mee_jax_spatial")


@pytest.mark.parametrize("suite", sorted(OBSERVATION_SIZES))
def test_get_environment_returns_the_adapter_with_its_sizes(suite):
    env = brax_envs.get_environment(f"mee_jax_{suite}")
    assert isinstance(env, BraxSuiteEnv) and isinstance(env, brax_envs.Env)
    assert (env.action_size, env.observation_size, env.backend) == (7, OBSERVATION_SIZES[suite], "mjx")
    assert env.observation_size == 8 + env.suite_env.object_state_dim + env.num_tasks


def test_a_fixed_task_outside_the_suite_is_refused_at_construction():
    with pytest.raises(ValueError, match="task_id 10 is outside the 'spatial' suite"):
        brax_envs.get_environment("mee_jax_spatial", task_id=10)


def test_sys_is_the_model_the_suite_env_simulates_with(spatial):
    original = spatial.sys
    assert original is spatial.suite_env.mjx_model
    replaced = original.replace(geom_friction=original.geom_friction * 2)
    spatial.sys = replaced
    try:
        assert spatial.suite_env.mjx_model is replaced
    finally:
        spatial.sys = original


def test_importing_envs_does_not_import_brax():
    code = "import sys, envs; assert 'brax' not in sys.modules, 'envs imported brax'"
    subprocess.run([sys.executable, "-c", code], check=True)


def _suite_state(success: bool, physics_error: bool = False, done: bool = False) -> SuiteState:
    """A state with only what `transition` reads (no MJX data)."""
    info = {"success": jnp.asarray(success), "physics_error": jnp.asarray(physics_error)}
    return SuiteState(None, {}, jnp.zeros(()), jnp.asarray(done), info)


@pytest.mark.parametrize("before, after, reward, done", [
    (_suite_state(False), _suite_state(False), 0.0, 0.0),
    (_suite_state(False), _suite_state(True, done=True), 1.0, 1.0),  # success turns true: the one reward
    (_suite_state(True, done=True), _suite_state(True, done=True), 0.0, 1.0),  # stepped on after success
    (_suite_state(False), _suite_state(False, physics_error=True, done=True), 0.0, 1.0),
    (_suite_state(False), _suite_state(False, done=True), 0.0, 0.0),  # the env's own time limit: not done
])
def test_reward_is_paid_when_success_turns_true_and_done_ignores_the_envs_time_limit(before, after, reward,
                                                                                    done):
    got_reward, got_done, metrics = transition(before, after)
    assert (float(got_reward), float(got_done)) == (reward, done)
    assert float(metrics["success"]) == float(after.info["success"])
    assert float(metrics["physics_error"]) == float(after.info["physics_error"])


def _random_policy(obs: jax.Array, key: jax.Array) -> tuple[jax.Array, dict]:
    """Uniform actions in [-1, 1]: (N, 7) for (N, obs) observations; brax's ``Policy`` signature."""
    return jax.random.uniform(key, (obs.shape[0], 7), minval=-1.0, maxval=1.0), {}


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_brax_wrappers_and_generate_unroll_drive_the_spatial_suite(spatial):
    wrapped = training.wrap(spatial, episode_length=EPISODE_LENGTH, action_repeat=1)

    @jax.jit
    def run(reset_keys, key):  # one program: the batched reset and the unroll
        first = wrapped.reset(reset_keys)
        final, data = acting.generate_unroll(wrapped, first, _random_policy, key, UNROLL,
                                             extra_fields=("truncation", "steps"))
        return first, final, data

    reset_keys = jax.random.split(jax.random.PRNGKey(0), NUM_ENVS)
    first, final, data = jax.device_get(run(reset_keys, jax.random.PRNGKey(1)))

    size = OBSERVATION_SIZES["spatial"]
    assert first.obs.shape == (NUM_ENVS, size) and first.obs.dtype == np.float32
    assert data.observation.shape == data.next_observation.shape == (UNROLL, NUM_ENVS, size)
    # The last 10 entries are the one-hot task id, the task the env runs.
    task_id = first.pipeline_state.info["task_id"]
    np.testing.assert_array_equal(first.obs[:, -10:], np.eye(10, dtype=np.float32)[task_id])
    np.testing.assert_array_equal(first.info["task_id"], task_id)

    # Episodes of 5 steps: the counter runs 1..5 twice, then 1, 2; truncation exactly at steps 5 and 10.
    step = np.arange(1, UNROLL + 1)
    expected_steps = (step - 1) % EPISODE_LENGTH + 1
    expected_truncation = (step % EPISODE_LENGTH == 0).astype(np.float32)
    extras = data.extras["state_extras"]
    np.testing.assert_array_equal(extras["steps"], np.repeat(expected_steps[:, None], NUM_ENVS, 1))
    np.testing.assert_array_equal(extras["truncation"], np.repeat(expected_truncation[:, None], NUM_ENVS, 1))
    # done = truncation at every step, so nothing succeeded (success would end an episode off the 5-step grid
    # and zero its truncation) and nothing diverged; random actions earn no reward.
    np.testing.assert_array_equal(1 - data.discount, extras["truncation"])
    np.testing.assert_array_equal(data.reward, 0.0)

    # After each truncation the AutoResetWrapper restarts from the first state of the same reset keys.
    for t in np.flatnonzero(expected_truncation):
        np.testing.assert_array_equal(data.next_observation[t], first.obs)
        np.testing.assert_array_equal(data.observation[t + 1], first.obs)
    moved = np.abs(data.next_observation[0, :, :3] - first.obs[:, :3]).max(axis=1)  # the TCP after step 1
    assert (moved > 1e-4).all(), moved
    # The env's own state was restored too: its step counter restarted at step 10 and counted steps 11 and 12.
    np.testing.assert_array_equal(final.pipeline_state.info["step"], 2)
    np.testing.assert_array_equal(final.info["steps"], 2)


def test_raw_key_data_converts_typed_keys_and_passes_raw_ones():
    raw = jax.random.split(jax.random.PRNGKey(3), 4)
    assert raw_key_data(raw) is raw
    typed = jax.random.split(jax.random.key(3), 4)
    converted = raw_key_data(typed)
    assert converted.shape == (4, 2) and converted.dtype == jnp.uint32
    np.testing.assert_array_equal(converted, raw)  # the same threefry keys in either form
    with pytest.raises(ValueError, match="rbg key has raw data of shape"):
        raw_key_data(jax.random.key(0, impl="rbg"))


@pytest.mark.slow
def test_typed_keys_batch_like_raw_ones_under_wrap_and_not_under_brax_alone(spatial):
    """Traced only (``jax.eval_shape``): brax's stack alone counts steps per key array, not per env, for typed
    keys (the failure this adapter's `wrap` avoids); under `wrap` both forms give per-env counters."""
    typed = jax.random.split(jax.random.key(0), NUM_ENVS)
    raw = jax.random.split(jax.random.PRNGKey(0), NUM_ENVS)
    brax_alone = jax.eval_shape(training.wrap(spatial, episode_length=EPISODE_LENGTH).reset, typed)
    assert brax_alone.info["steps"].shape == ()
    wrapped = wrap(spatial, episode_length=EPISODE_LENGTH)
    for keys in (typed, raw):
        state = jax.eval_shape(wrapped.reset, keys)
        assert state.info["steps"].shape == state.info["truncation"].shape == (NUM_ENVS,)
        stepped = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((NUM_ENVS, 7), jnp.float32))
        assert stepped.obs.shape == (NUM_ENVS, OBSERVATION_SIZES["spatial"])


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_wrap_resets_and_steps_from_typed_keys_as_brax_does_from_raw_ones(spatial):
    """One program: brax's own stack from raw keys (the reference) and `wrap` from the same keys typed, reset
    and one step each; the states agree exactly."""
    reference_env, wrapped = training.wrap(spatial, episode_length=EPISODE_LENGTH), wrap(spatial, EPISODE_LENGTH)
    action = jnp.tile(jnp.array([0.5, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0], jnp.float32), (NUM_ENVS, 1))

    @jax.jit
    def run(raw, typed):
        reference, state = reference_env.reset(raw), wrapped.reset(typed)
        return reference, reference_env.step(reference, action), state, wrapped.step(state, action)

    raw = jax.random.split(jax.random.PRNGKey(5), NUM_ENVS)
    reference, reference_step, state, stepped = jax.device_get(run(raw, jax.random.split(jax.random.key(5),
                                                                                           NUM_ENVS)))
    for expected, got in ((reference, state), (reference_step, stepped)):
        np.testing.assert_array_equal(got.obs, expected.obs)
        np.testing.assert_array_equal(got.info["steps"], expected.info["steps"])
    np.testing.assert_array_equal(stepped.info["steps"], np.ones(NUM_ENVS))
    assert not np.array_equal(stepped.obs, state.obs)  # the step moved the gripper


@pytest.mark.slow
def test_domain_randomisation_swaps_the_model_per_env(spatial):
    def randomize(model):
        """Friction scaled by 0.5..1.5 across the batch; every other field shared."""
        scale = jnp.linspace(0.5, 1.5, NUM_ENVS)
        batched = model.tree_replace({"geom_friction": model.geom_friction[None] * scale[:, None, None]})
        in_axes = jax.tree.map(lambda _: None, model).tree_replace({"geom_friction": 0})
        return batched, in_axes

    original = spatial.sys
    wrapped = training.wrap(spatial, episode_length=EPISODE_LENGTH, action_repeat=1,
                            randomization_fn=randomize)
    reset_keys = jax.random.split(jax.random.PRNGKey(0), NUM_ENVS)
    state = jax.eval_shape(wrapped.reset, reset_keys)  # traced with a batched model; nothing compiled
    stepped = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((NUM_ENVS, 7), jnp.float32))
    assert stepped.obs.shape == (NUM_ENVS, OBSERVATION_SIZES["spatial"])
    assert stepped.pipeline_state.data.qpos.shape[0] == NUM_ENVS
    assert spatial.sys is original  # the wrapper put the shared model back
