"""A run's policy fields over its preset: the single-step regression policies and BC-DP's 12-block head."""

import dataclasses

import jax
import numpy as np
import pytest

from mee_jax.batch import synthetic_batch
from mee_jax.data.rlds import write_dataset
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode
from mee_jax.models import example_batch, make_policy
from mee_jax.training.config import PRESETS, parse_args
from mee_jax.training.loop import train
from mee_jax.training.run import load_run


@pytest.mark.parametrize("changes, message", [
    ({"action_chunk": 1}, "replan_steps 2 exceeds action_chunk 1"),
    ({"action_chunk": 0, "replan_steps": 1}, "action_chunk must be an integer >= 1, got 0"),
    ({"action_chunk": 1, "replan_steps": 1, "policy": "flow_matching"}, "action_chunk is for the regression"),
    ({"denoiser_depth": 12}, "denoiser_depth is for the generative policies"),
    ({"denoiser_depth": 0, "policy": "bc_diffusion"}, "denoiser_depth must be an integer >= 1, got 0"),
])
def test_overrides_are_refused_where_they_cannot_apply(changes, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(PRESETS["demo"], **changes)


def test_overrides_reach_the_policy_config_and_the_flags():
    config = dataclasses.replace(PRESETS["paper-small"], action_chunk=1)
    assert config.model_overrides() == {"chunk": 1}
    assert make_policy(config.policy, config.model_preset, **config.model_overrides()).config.chunk == 1
    assert PRESETS["paper-small"].model_overrides() == {}
    config, _ = parse_args(["--preset", "paper-small", "--policy", "bc_diffusion", "--denoiser-depth", "12"])
    policy = make_policy(config.policy, config.model_preset, **config.model_overrides())
    assert (policy.config.denoiser_depth, make_policy("bc_diffusion", "paper").config.denoiser_depth) == (12, 8)
    shapes = jax.eval_shape(lambda batch: policy.init(jax.random.key(0), batch), example_batch(policy.config))
    blocks = [key for key in shapes["params"]["denoiser"] if key.startswith("DiTBlock_")]
    assert sorted(blocks, key=lambda key: int(key.rsplit("_", 1)[1])) == [f"DiTBlock_{i}" for i in range(12)]


@pytest.mark.slow
def test_a_single_step_run_trains_on_one_step_chunks_and_restores_them(tmp_path):
    episodes = [synthetic_episode(seed, num_steps=10, image_size=16, task_id=seed % 2) for seed in range(4)]
    dataset = write_dataset(episodes, root=tmp_path, name="synthetic_16px", image_size=16,
                            object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    config = dataclasses.replace(PRESETS["demo"], dataset_dir=str(dataset), observation="rgb", image_size=16,
                                 model_preset="tiny", batch_size=4, steps=2, log_every=1, validate_every=0,
                                 checkpoint_every=2, eval_trials=0, action_chunk=1, replan_steps=1)
    run = load_run(train(config, tmp_path / "run"))
    assert run.config.action_chunk == 1 and run.policy.config.chunk == 1
    batch = synthetic_batch(0, batch_size=2, history=run.policy.config.history, chunk=1, image_size=16,
                            vocab_size=run.policy.config.vocab_size)
    actions = run.policy.act(run.params, batch, jax.random.key(0))
    assert actions.shape[-2:] == (1, 7) and np.all(np.isfinite(actions))
