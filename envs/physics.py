"""Which physics engine steps the environments: ``mjx`` (MJX, compiled with the JAX step) or ``c`` (MuJoCo C
on the CPU's threads, `envs.rollout_c`), chosen per call.

On a CPU, MuJoCo C is far faster (``bench/results/rollouts_cpu.md``) and needs no compile of the physics; on an
accelerator, MJX runs the whole batch on the device. The default follows JAX's default backend. The same
initial states, policy and observations feed both; episodes differ only by the engines' contact details.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import EVALUATION_SEED, Env, State

PHYSICS: tuple[str, ...] = ("mjx", "c")


def default_physics() -> str:
    """``c`` when JAX's default backend is the CPU, else ``mjx``."""
    return "c" if jax.default_backend() == "cpu" else "mjx"


def resolve(physics: str | None) -> str:
    """``physics``, or the default for None; a ``ValueError`` naming the value if it is not one of `PHYSICS`."""
    if physics is None:
        return default_physics()
    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {PHYSICS}, got {physics!r}")
    return physics


def rollout_function(physics: str | None) -> Callable:
    """The batched rollout of ``physics`` (`envs.rollout.rollout` or `envs.rollout_c.rollout`; same signature)."""
    if resolve(physics) == "c":
        from envs import rollout_c

        return rollout_c.rollout
    from envs import rollout

    return rollout.rollout


def initial_states(env: Env, task_id: int, num: int = 50, seed: int = EVALUATION_SEED,
                   physics: str | None = None) -> State:
    """`Env.initial_states` with the reset's forward pass run by ``physics``: the same layouts (a pure function
    of (task_id, num, seed)), so under ``c`` no MJX program is compiled."""
    if resolve(physics) == "mjx":
        return env.initial_states(task_id, num, seed)
    from envs.physics_c import BatchPhysics, with_live_fields

    data = env.initial_data_batch(task_id, num, seed)
    task_ids = jnp.full((num,), task_id, jnp.int32)
    slots = data._impl.contact.dist.shape[-1]
    with BatchPhysics(env.mj_model, num, slots, cameras=env.render_images, threads=1) as physics_c:
        physics_c.load(*(np.asarray(getattr(data, name), np.float64)
                         for name in ("qpos", "qvel", "mocap_pos", "mocap_quat", "ctrl")))
        arrays = physics_c.arrays
    return _start_episodes(env, with_live_fields(data, arrays), task_ids)


@functools.partial(jax.jit, static_argnames=("env",))
def _start_episodes(env: Env, data, task_ids: jax.Array) -> State:
    return jax.vmap(env.start_episode)(data, task_ids)
