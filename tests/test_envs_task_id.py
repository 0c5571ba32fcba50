"""A task id outside the suite is refused (concrete) or flagged in ``info`` (traced), never silently another task.

The eager checks fail before any simulation; the traced case compiles one batched reset (tens of seconds).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs


@pytest.fixture(scope="module")
def spatial():
    return envs.make("spatial", image_size=16, render=False)


def test_the_spatial_suite_has_ten_tasks(spatial):
    assert spatial.num_tasks == 10


@pytest.mark.parametrize("task_id", [10, 99, -1, np.int64(10), np.int32(-1), jnp.asarray(12), np.array([3, 10])])
def test_a_concrete_task_id_outside_the_suite_is_refused_by_reset(spatial, task_id):
    bad = next(int(t) for t in np.atleast_1d(np.asarray(task_id)) if not 0 <= t < 10)
    with pytest.raises(ValueError, match=rf"^task_id {bad} is outside the 'spatial' suite, whose tasks are 0\.\.9$"):
        spatial.reset(jax.random.key(0), task_id)


@pytest.mark.parametrize("task_id", [1.5, np.float32(2.0), True])
def test_a_non_integer_task_id_is_refused(spatial, task_id):
    with pytest.raises(ValueError, match="^task_id must be an integer"):
        spatial.reset(jax.random.key(0), task_id)


@pytest.mark.parametrize("task_id", [10, -1])
def test_initial_states_refuse_a_task_id_outside_the_suite(spatial, task_id):
    with pytest.raises(ValueError, match=f"^task_id {task_id} is outside the 'spatial' suite"):
        spatial.initial_states(task_id, 2, seed=0)


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_a_traced_task_id_outside_the_suite_is_flagged_in_info(spatial):
    task_ids = jnp.array([0, 9, 10, -1, 99], jnp.int32)
    keys = jax.random.split(jax.random.key(0), len(task_ids))
    states = jax.jit(jax.vmap(spatial.reset))(keys, task_ids)  # traced: nothing to check eagerly
    np.testing.assert_array_equal(states.info["invalid_task"], [False, False, True, True, True])
    np.testing.assert_array_equal(states.info["task_id"], task_ids)
