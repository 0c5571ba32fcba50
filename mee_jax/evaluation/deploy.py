"""A trained run as a plain function: raw observations and instructions in, raw actions out.

    from mee_jax import load_policy

    policy = load_policy("runs/spatial_tmee")          # the latest checkpoint (step=N for another)
    policy.reset(["pick up the black bowl ... and place it on the plate"] * num_envs)
    action = policy(observation)                       # observation: the env's obs dict, batched (N, ...)

Inside, it is exactly the policy ``eval.py`` rolls out (:class:`mee_jax.evaluation.policy.CheckpointPolicy`): the
observation history, the normalisation of states and actions, the tokenisation of the instructions and the
run's chunk execution (binarised gripper, open-loop replanning, temporal ensembling) are kept in the object, and
one jitted step maps a batch of observations to a batch of actions in the environment's units.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from mee_jax.evaluation.policy import CheckpointPolicy
from mee_jax.evaluation.report import execution_settings
from mee_jax.training.run import TrainedRun, load_run


class _Observed(NamedTuple):
    """The two fields of an environment state the policy reads."""

    obs: dict
    info: dict


class LoadedPolicy:
    """A trained run that maps a batch of raw observations to raw actions, keeping its own history.

    Call :meth:`reset` with one instruction per environment at the start of each episode, then call the object
    once per control step with the environments' observation dict (the cameras, ``image`` and, where the
    suite has one, ``wrist_image``, uint8 (N, S, S, 3),
    ``state`` (N, 8), ``object_state`` (N, M): the keys the run's observation mode reads). Returns (N, 7)
    float32 actions.
    """

    def __init__(self, run: TrainedRun, execution: dict | None = None, seed: int = 0):
        self.run = run
        self.settings = execution_settings(run.config, execution)
        self._rng = jax.random.key(seed)
        self._params = jax.device_put(run.params)
        self._tokens: np.ndarray | None = None  # (N, L) of the current episodes
        self._carry: dict | None = None
        template = CheckpointPolicy(run.policy, run.stats, np.zeros((1, 1), np.int32), run.config.image_size,
                                    **self.settings)
        self._template = template

        def step(carry, state, key, tokens):  # the tokens are an argument: a new episode does not recompile
            return dataclasses.replace(template, instruction_tokens=tokens).step(carry, state, key)

        self._step = jax.jit(step)

    @property
    def observation_keys(self) -> tuple[str, ...]:
        from mee_jax.batch import observation_keys

        config = self.run.policy.config
        return observation_keys(config.observation, config.cameras)

    def reset(self, instructions: Sequence[str]) -> None:
        """Starts new episodes, one per instruction (an empty history; the tokens of these instructions)."""
        if isinstance(instructions, str) or not len(instructions):
            raise ValueError("reset needs a non-empty list of instructions, one per environment")
        self._tokens = self.run.tokenizer.encode(list(instructions))
        self._carry = self._template.initial_carry(self._params, len(instructions))

    def __call__(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """The actions (N, 7) for the current observations of the N environments."""
        if self._carry is None:
            raise RuntimeError("call reset(instructions) before the first step")
        missing = sorted(set(self.observation_keys) - set(observation))
        if missing:
            raise KeyError(f"the observation lacks {missing}; this policy reads {list(self.observation_keys)}")
        num_envs = self._tokens.shape[0]
        obs = {key: np.asarray(observation[key]) for key in self.observation_keys}
        for key, value in obs.items():
            if value.shape[0] != num_envs:
                raise ValueError(f"observation {key!r} has a batch of {value.shape[0]}, reset was given "
                                 f"{num_envs} instructions")
        self._rng, key = jax.random.split(self._rng)
        state = _Observed(obs, {"task_id": np.arange(num_envs, dtype=np.int32)})
        self._carry, action = self._step(self._carry, state, key, self._tokens)
        return np.asarray(action)


def load_policy(run_dir: str | pathlib.Path, *, step: int | None = None, execution: dict | None = None,
                seed: int = 0) -> LoadedPolicy:
    """The run's checkpoint ``step`` (default: the latest) as a :class:`LoadedPolicy`. ``execution`` overrides
    the run's chunk execution, e.g. ``{"replan_steps": 1}``; ``seed`` feeds generative heads' noise."""
    return LoadedPolicy(load_run(run_dir, step), execution, seed)
