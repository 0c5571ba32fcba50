"""Batched episodes with MuJoCo C physics: `envs.rollout.rollout`'s signature and result, for CPUs.

Each control step is three calls: a jitted JAX function (the policy's step, then `Env.command`: the action's
mocap target and finger controls), MuJoCo C (`envs.physics_c.BatchPhysics`: the physics steps of the running
environments, on one thread per core), and a jitted JAX function (`Env.conclude_step`: predicates, reward,
done, observations and cameras). The policy, observations, predicates and experts are the same functions as
under MJX; only the physics engine differs, so episodes agree with MJX's up to the engines' contact details
(``tests/test_rollout_c.py``).

As in `envs.rollout`, a finished episode's state is frozen (here it is not stepped at all), the loop stops once
every episode is done, and a recorded trajectory has ``max_steps`` rows, those after the end holding the final
state with zero actions.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import Env, State
from envs.physics_c import BatchPhysics, with_live_fields
from envs.rollout import RolloutResult


@functools.partial(jax.jit, static_argnames=("env", "policy"))
def _command(env: Env, policy, policy_carry, state: State, rng: jax.Array):
    """(policy carry, the policy's actions (N, 7), sanitised actions (N, 7), invalid (N,), mocap_pos,
    mocap_quat, ctrl (N, ...)): everything before the physics."""
    policy_carry, action = policy.step(policy_carry, state, rng)
    data, sanitised, invalid = jax.vmap(env.command)(state, action)
    return policy_carry, action, sanitised, invalid, data.mocap_pos, data.mocap_quat, data.ctrl


@functools.partial(jax.jit, static_argnames=("env",))
def _conclude(env: Env, state: State, arrays: dict, max_speed: jax.Array, physics_error: jax.Array,
              action: jax.Array, invalid: jax.Array):
    """(obs, reward, done, info) after the physics, finished episodes' frozen. The physics state itself is not
    an output: it is the ``arrays`` the caller already holds, and passing the rest of ``mjx.Data`` through
    would copy it every step."""
    data = with_live_fields(state.data, arrays)
    stepped = jax.vmap(env.conclude_step)(state, data, max_speed, physics_error, action, invalid)

    def freeze(old, new):
        return jnp.where(state.done.reshape(state.done.shape + (1,) * (new.ndim - 1)), old, new)

    previous = (state.obs, state.reward, state.done, state.info)
    return jax.tree.map(freeze, previous, (stepped.obs, stepped.reward, stepped.done, stepped.info))


def rollout(env: Env, policy, initial_states: State, max_steps: int, rng: jax.Array, record: bool = False,
            policy_carry=None, threads: int | None = None, timings: dict[str, float] | None = None
            ) -> RolloutResult:
    """Run ``policy`` from the batched ``initial_states`` (N envs) for ``max_steps`` control steps under
    MuJoCo C physics; arguments and result as `envs.rollout.rollout`. ``threads``: physics threads (default
    one per core). ``timings``: if given, seconds are added to its keys ``command`` (the policy and the action's
    controls, JAX), ``physics`` (MuJoCo C), ``conclude`` (observations and predicates, JAX), ``record`` (copying
    the recorded rows) and ``setup`` (loading the initial states), the process's CPU seconds to the same keys
    with ``_cpu`` appended, and the physics steps taken to ``physics_steps``."""
    timings = {} if timings is None else timings
    clock = _Clock(timings)
    num_envs = initial_states.done.shape[0]
    data = initial_states.data
    contact_slots = data._impl.contact.dist.shape[-1]
    step_rngs = jax.random.split(rng, max_steps)
    carry = policy.init(num_envs) if policy_carry is None else policy_carry
    state = initial_states
    rows = []
    with BatchPhysics(env.mj_model, num_envs, contact_slots, cameras=env.render_images, threads=threads) as physics:
        physics.load(*(np.asarray(getattr(data, name), np.float64)
                       for name in ("qpos", "qvel", "mocap_pos", "mocap_quat", "ctrl")))
        done = np.asarray(state.done)
        step = 0
        clock.lap("setup")
        while step < max_steps and not done.all():
            carry, action, sanitised, invalid, mocap_pos, mocap_quat, ctrl = _command(
                env, policy, carry, state, step_rngs[step])
            mocap_pos, mocap_quat, ctrl = (np.asarray(x, np.float64) for x in (mocap_pos, mocap_quat, ctrl))
            clock.lap("command")
            max_speed, physics_error = physics.step(mocap_pos, mocap_quat, ctrl, ~done, env.substeps)
            timings["physics_steps"] = timings.get("physics_steps", 0) + int((~done).sum()) * env.substeps
            clock.lap("physics")
            arrays = jax.device_put(physics.arrays)
            obs, reward, next_done, info = _conclude(env, state, arrays, max_speed, physics_error, sanitised,
                                                     invalid)
            previous, state = state, State(with_live_fields(state.data, arrays), obs, reward, next_done, info)
            done = np.asarray(next_done)
            clock.lap("conclude")
            if record:
                rows.append(jax.device_get(dict(previous.obs, action=action, active=~previous.done, done=next_done,
                                                success=info["success"])))
                clock.lap("record")
            step += 1
    invalid_actions = state.info["invalid_actions"]
    if not record:
        return RolloutResult(state.info["success"], state.info["step"], invalid_actions=invalid_actions)
    return RolloutResult(state.info["success"], state.info["step"], _trajectory(rows, state, max_steps),
                         invalid_actions)


class _Clock:
    """Adds the wall seconds since the previous lap to ``timings[name]``, and this process's CPU seconds (all
    threads) to ``timings[name + "_cpu"]``: on a shared machine the CPU time is what the work cost."""

    def __init__(self, timings: dict[str, float]):
        self.timings, self.last, self.last_cpu = timings, time.perf_counter(), time.process_time()

    def lap(self, name: str) -> None:
        now, now_cpu = time.perf_counter(), time.process_time()
        self.timings[name] = self.timings.get(name, 0.0) + now - self.last
        self.timings[name + "_cpu"] = self.timings.get(name + "_cpu", 0.0) + now_cpu - self.last_cpu
        self.last, self.last_cpu = now, now_cpu


def _trajectory(rows: list[dict], final: State, max_steps: int) -> dict[str, np.ndarray]:
    """Batch-major (N, max_steps, ...) arrays of the recorded ``rows``, padded with the frozen final state."""
    final_row = jax.device_get(dict(final.obs, active=~final.done, done=final.done, success=final.info["success"]))
    final_row["active"] = np.zeros_like(final_row["active"])
    if rows:
        final_row["action"] = np.zeros_like(rows[0]["action"])
    else:  # every episode was done before the first step: no action was ever chosen
        final_row["action"] = np.zeros((final.done.shape[0], 7), np.float32)
    padded = rows + [final_row] * (max_steps - len(rows))
    return {key: np.stack([row[key] for row in padded], axis=1) for key in final_row}
