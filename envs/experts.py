"""Scripted experts: one batched JAX state machine for every task of every suite.

A task's goals are achieved in order, each by one primitive of `envs.primitives` (the goal's ``primitive``:
pick-and-place, push or actuate). The expert is that sequence: each step it runs the current goal's primitive,
moves to the next goal once the primitive finishes (the last goal's final phase holds), and turns the primitive's
command into an action. The stage (which goal), the phase within the primitive and a timer are the carry
(`ExpertCarry`); the expert reads privileged state (object, fixture and joint poses from ``State.data``) and the
suite's tables (`envs.tables`).

Diversity for demonstrations: ``noise_scale`` adds Gaussian noise to the motion dimensions of each action;
``timing_jitter`` adds 0..timing_jitter extra steps to each close and release.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import robot, rotations
from envs.core import Env, State
from envs.primitives import (
    Command,
    ExpertCarry,
    Hand,
    actuate,
    hand_pose,
    pick_and_place,
    push,
    wrap_half_turn,
)
from envs.suites.base import NO_GOAL, Primitive
from envs.tables import SuiteTables

# The function of each primitive kind, ``(tables, carry, state) -> Command``.
PRIMITIVES: dict[Primitive, Callable[[SuiteTables, ExpertCarry, State], Command]] = {
    Primitive.PICK_PLACE: pick_and_place,
    Primitive.PUSH: push,
    Primitive.ACTUATE: actuate,
}


class ExpertPolicy(NamedTuple):
    """A scripted expert as a batched ``envs.rollout`` policy: ``init(num_envs) -> carry``; ``step(carry, state,
    rng) -> (carry, actions (N, 7))``."""

    init: Callable
    step: Callable


def used_primitives(tables: SuiteTables) -> tuple[Primitive, ...]:
    """The primitives the suite's tasks use, in `Primitive` order: only these are traced (a suite without
    articulations has no joints to actuate)."""
    goals = tables.goals
    return tuple(Primitive(kind) for kind in sorted(set(np.asarray(goals.primitive)[goals.kind != NO_GOAL].tolist())))


def primitive_command(tables: SuiteTables, primitives: tuple[Primitive, ...], carry: ExpertCarry,
                      state: State) -> Command:
    """The command of the current goal's primitive (one of ``primitives``), for one environment."""
    kind = tables.goals.at(state.info["task_id"], carry.stage).primitive
    command = None
    for primitive in primitives:
        candidate = PRIMITIVES[primitive](tables, carry, state)
        command = candidate if command is None else jax.tree.map(
            lambda new, old, primitive=primitive: jnp.where(kind == primitive, new, old), candidate, command)
    return command


def next_carry(tables: SuiteTables, carry: ExpertCarry, state: State, command: Command, jitter_key: jax.Array,
               timing_jitter: int) -> ExpertCarry:
    """The carry after ``command``: the next goal (phase 0) once the primitive finishes and the task has one,
    else the primitive's next phase; the timer restarts, and a new jitter (0..timing_jitter) is drawn, whenever
    the phase or the goal changes."""
    next_stage_exists = carry.stage + 1 < jnp.asarray(tables.goal_count)[state.info["task_id"]]
    move_on = command.finished & next_stage_exists
    stage = jnp.where(move_on, carry.stage + 1, carry.stage)
    phase = jnp.where(move_on, 0, command.next_phase)
    changed = (phase != carry.phase) | (stage != carry.stage)
    timer = jnp.where(changed, 0, carry.timer + 1)
    jitter = jnp.where(changed, jax.random.randint(jitter_key, (), 0, timing_jitter + 1), carry.jitter)
    return ExpertCarry(stage, phase, timer, jitter)


def command_action(command: Command, hand: Hand, noise_key: jax.Array, noise_scale: float) -> jax.Array:
    """(7,) action in [-1, 1] for ``command``: motion proportional to the position error (capped at the speed
    limit); rotation that keeps the hand pointing down with the finger axis at the commanded angle while
    ``align`` (a held object is not turned); plus ``noise_scale`` Gaussian noise on the 6 motion dimensions;
    gripper +1 (closed) or -1."""
    error = command.target - hand.position
    move = jnp.clip(error / robot.POSITION_SCALE, -command.speed_limit, command.speed_limit)
    yaw_error = wrap_half_turn(command.finger_angle - hand.finger_angle)
    desired_finger_angle = hand.finger_angle + jnp.where(command.align, yaw_error, 0.0)
    # Pointing down with local y along angle φ is R_z(φ + π/2) R_x(π).
    desired_quat = rotations.quat_mul(rotations.yaw_quat(desired_finger_angle + np.pi / 2),
                                      jnp.asarray(robot.POINTING_DOWN))
    rotation_error = rotations.quat_to_axis_angle(rotations.quat_mul(desired_quat, rotations.quat_conj(hand.quat)))
    turn = jnp.clip(rotation_error / robot.ROTATION_SCALE, -1.0, 1.0)
    motion = jnp.concatenate([move, turn])
    motion = motion + noise_scale * jax.random.normal(noise_key, motion.shape)
    return jnp.concatenate([jnp.clip(motion, -1.0, 1.0), jnp.where(command.grip, 1.0, -1.0)[None]])


def expert_step(tables: SuiteTables, primitives: tuple[Primitive, ...], carry: ExpertCarry, state: State,
                rng: jax.Array, noise_scale: float = 0.0, timing_jitter: int = 0) -> tuple[ExpertCarry, jax.Array]:
    """One environment's expert step: (next carry, (7,) action)."""
    jitter_key, noise_key = jax.random.split(rng)
    command = primitive_command(tables, primitives, carry, state)
    action = command_action(command, hand_pose(tables, state), noise_key, noise_scale)
    return next_carry(tables, carry, state, command, jitter_key, timing_jitter), action


def expert_policy(env: Env, noise_scale: float = 0.0, timing_jitter: int = 0) -> ExpertPolicy:
    """The scripted expert for ``env``'s suite (all tasks)."""
    tables = env.tables
    primitives = used_primitives(tables)

    def init(num_envs: int) -> ExpertCarry:
        zeros = jnp.zeros((num_envs,), jnp.int32)
        return ExpertCarry(stage=zeros, phase=zeros, timer=zeros, jitter=zeros)

    def single(carry: ExpertCarry, state: State, rng: jax.Array) -> tuple[ExpertCarry, jax.Array]:
        return expert_step(tables, primitives, carry, state, rng, noise_scale, timing_jitter)

    def step(carry: ExpertCarry, state: State, rng: jax.Array) -> tuple[ExpertCarry, jax.Array]:
        rngs = jax.random.split(rng, state.done.shape[0])
        return jax.vmap(single)(carry, state, rngs)

    return ExpertPolicy(init, step)
