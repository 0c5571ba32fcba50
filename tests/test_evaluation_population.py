"""Population evaluation (mee_jax.evaluation.population): each member acts in the population as it acts
alone, and its block of the batch becomes its own report."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax.data.stats import NormalizationStats
from mee_jax.evaluation.policy import CheckpointPolicy
from mee_jax.evaluation.population import PopulationPolicy, member_reports
from mee_jax.models import example_batch, make_policy

OBJECT_DIM, ENVS, MEMBERS, TASKS = 5, 3, 2, 2


class FakeState(NamedTuple):  # the fields of envs.core.State that CheckpointPolicy reads (a pytree)
    obs: dict
    info: dict


def stats() -> NormalizationStats:
    rng = np.random.default_rng(0)
    return NormalizationStats(
        state_mean=rng.normal(size=8).astype(np.float32), state_std=np.full(8, 0.5, np.float32),
        action_center=np.full(7, 0.1, np.float32), action_half_range=np.full(7, 0.8, np.float32),
        action_q01=-np.ones(7, np.float32), action_q99=np.ones(7, np.float32), action_passthrough=np.zeros(7, bool),
        object_state_mean=np.zeros(OBJECT_DIM, np.float32), object_state_std=np.ones(OBJECT_DIM, np.float32))


def random_state(rng: np.random.Generator, envs: int) -> FakeState:
    obs = {"state": jnp.asarray(rng.normal(size=(envs, 8)), jnp.float32),
           "object_state": jnp.asarray(rng.normal(size=(envs, OBJECT_DIM)), jnp.float32)}
    return FakeState(obs, {"task_id": jnp.asarray(rng.integers(0, TASKS, envs), jnp.int32)})


def test_each_member_acts_in_the_population_as_it_acts_alone():
    policy = make_policy("bc_transformer", "tiny", vocab_size=16, observation="low_dim",
                         object_state_dim=OBJECT_DIM)
    zeros = jax.tree.map(lambda spec: jnp.zeros(spec.shape, spec.dtype), example_batch(policy.config))
    params = [policy.init(jax.random.key(member), zeros) for member in range(MEMBERS)]
    length = zeros["instruction_tokens"].shape[-1]
    tokens = np.arange(TASKS * length, dtype=np.int32).reshape(TASKS, length) % 16
    # Open-loop execution of 2-step chunks: the execution state in the carry is per member too.
    member = CheckpointPolicy(policy, stats(), tokens, image_size=8, replan_steps=2)
    population = PopulationPolicy(member, MEMBERS)
    alone_step, population_step = jax.jit(member.step), jax.jit(population.step)
    alone = [member.initial_carry(p, ENVS) for p in params]
    together = population.initial_carry(jax.tree.map(lambda *leaves: jnp.stack(leaves), *params), ENVS)
    rng = np.random.default_rng(1)
    for t in range(3):
        states = [random_state(rng, ENVS) for _ in range(MEMBERS)]
        key = jax.random.key(10 + t)
        expected = []
        for index in range(MEMBERS):
            alone[index], actions = alone_step(alone[index], states[index], key)
            expected.append(np.asarray(actions))
        batch = jax.tree.map(lambda *leaves: jnp.concatenate(leaves), *states)
        together, actions = population_step(together, batch, key)
        assert actions.shape == (MEMBERS * ENVS, 7)
        np.testing.assert_allclose(np.asarray(actions), np.concatenate(expected), rtol=1e-5, atol=1e-6,
                                   err_msg=f"step {t}")
    # The members really differ (else the check above could not tell them apart).
    assert not np.allclose(expected[0], expected[1])


def test_member_reports_split_the_batch_member_major_then_task_major():
    # 2 members x 2 tasks x 3 trials; member 1 succeeds in task 1's trials 0 and 2 only.
    success = np.zeros(12, bool)
    success[[0, 1, 2, 3]] = True  # member 0: task 0 all three, task 1 trial 0
    success[[9, 11]] = True
    first, second = member_reports(success, 2, 2, 3, ["a", "b"])
    assert [task["successes"] for task in first["tasks"]] == [3, 1]
    assert [task["successes"] for task in second["tasks"]] == [0, 2]
    assert first["success_rate"] == 4 / 6 and second["success_rate"] == 2 / 6
    assert second["tasks"][1] == {"instruction": "b", "successes": 2, "trials": 3, "success_rate": 2 / 3}
