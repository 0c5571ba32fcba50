"""The train step's public signature and the one source of its learning rate (mee_jax.training.step)."""

import dataclasses
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mee_jax.training.config import TrainConfig
from mee_jax.training.step import (
    learning_rate_schedule,
    make_train_step,
    optimizer_and_schedule,
    optimizer_for,
    train_step_fn,
)


def test_make_train_step_has_the_parameters_of_train_step_fn_plus_devices():
    made, per_device = inspect.signature(make_train_step), inspect.signature(train_step_fn)
    assert list(made.parameters) == [*per_device.parameters, "devices"]
    for name, parameter in per_device.parameters.items():
        assert made.parameters[name].kind == parameter.kind and made.parameters[name].default == parameter.default
    assert made.parameters["devices"].kind is inspect.Parameter.KEYWORD_ONLY


@pytest.mark.parametrize("changes", [{}, {"warmup_steps": 5}, {"lr_schedule": "cosine", "warmup_steps": 3}])
def test_the_optimizer_and_the_logged_rate_come_from_one_call(changes):
    config = dataclasses.replace(TrainConfig(), learning_rate=1e-3, **changes)
    optimizer, schedule = optimizer_and_schedule(config, 40)
    expected = learning_rate_schedule(config, 40)
    np.testing.assert_allclose([schedule(s) for s in range(0, 41, 5)], [expected(s) for s in range(0, 41, 5)])
    params = {"w": jnp.ones(3)}
    assert jax.tree.structure(optimizer.init(params)) == jax.tree.structure(optimizer_for(config, 40).init(params))
