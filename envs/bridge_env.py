"""The Bridge suite's environment: `envs.core.Env` with the WidowX-like arm (`envs.widowx`) for the floating
gripper, SimplerEnv-WidowX's 5 Hz control, one third-person camera, fixed evaluation episodes and success rule.

What differs from the LIBERO-style suites, and why:
* Robot: the arm's joint servos take the inverse kinematics of the commanded TCP pose (`envs.widowx`); the action
  is the same 7-D delta end-effector + absolute gripper convention, at Bridge's 5 Hz (``control_dt`` 0.2 s).
* Observations: ``image`` (the ``third_person`` camera; Bridge has no wrist camera), ``state`` (8,)
  as in `envs.robot.proprioception` (TCP position, orientation, fingers), ``object_state`` (what is parked off
  the table reads as standing unrotated at the workspace centre, `BridgeEnv.object_state`).
* Evaluation episodes: ``initial_states(task, n, seed=EVALUATION_SEED)`` are SimplerEnv's grid episodes 0..n-1
  of the task (24 per task, `envs.suites.bridge.evaluation_layout`); other seeds give fresh random layouts.
* Success (SimplerEnv's ``PutOnInScene`` rule, `simpler_success`): the source's bounding-box centre within the
  target's half diagonal (xy) + 3 mm, its height above the target's centre positive and at most 2 cm more than
  the two half heights, and the source touching nothing but the target. SimplerEnv also lets the source touch
  the robot, and judges success at the episode's end; episodes here end at the first success, so the source must
  touch the target and have been released (touching no finger) — what holds at SimplerEnv's end for a resting
  object.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs import predicates, widowx
from envs.core import EVALUATION_SEED, Env, State
from envs.suites import bridge
from envs.suites.base import SuiteSpec
from envs.tables import HandIndices

SIMPLER_XY_MARGIN = 0.003  # SimplerEnv: xy offset <= the target's half diagonal + 3 mm
SIMPLER_Z_MARGIN = 0.02  # SimplerEnv: the gap between the bounding boxes <= 2 cm
# The observed position of what is parked off the table (`BridgeEnv.object_state`): the workspace centre, table
# height. Parked things stand at x >= PARK_X; nothing on the table is beyond half that.
ABSENT_POSITION = (*bridge.WORKSPACE_CENTRE, 0.0)
PARKED_BEYOND_X = bridge.PARK_X / 2


def simpler_success(source_position: jax.Array, source_half: jax.Array, target_centre: jax.Array,
                    target_half: jax.Array, touches_target: jax.Array, touches_other: jax.Array) -> jax.Array:
    """SimplerEnv's ``PutOnInScene`` success for one source/target pair (bool scalar).

    Positions (3,) are bounding-box centres, halves (3,) bounding-box half extents; ``touches_target``: the source
    rests on the target; ``touches_other``: it touches anything else (the table, the robot).
    """
    offset = source_position - target_centre
    xy = jnp.linalg.norm(offset[:2]) <= jnp.linalg.norm(target_half[:2]) + SIMPLER_XY_MARGIN
    z = (offset[2] > 0) & (offset[2] - target_half[2] - source_half[2] <= SIMPLER_Z_MARGIN)
    return xy & z & touches_target & ~touches_other


def touches_other_than(data: mjx.Data, geom_body: np.ndarray, body: jax.Array, allowed: jax.Array) -> jax.Array:
    """Whether any geom of ``body`` touches a geom of a body other than itself and ``allowed`` (bool scalar)."""
    contact = data._impl.contact
    if contact.dist.shape[0] == 0:
        return jnp.zeros((), bool)
    bodies = jnp.asarray(geom_body)[contact.geom]  # (C, 2)
    involves = (bodies[:, 0] == body) | (bodies[:, 1] == body)
    other = jnp.where(bodies[:, 0] == body, bodies[:, 1], bodies[:, 0])
    return jnp.any(involves & (other != allowed) & (other != body) & (contact.dist < predicates.TOUCH_DISTANCE))


class BridgeEnv(Env):
    """SimplerEnv-WidowX's four tasks on the WidowX-like arm. Build with ``envs.make("bridge")``."""

    control_dt = 0.2
    camera_names: ClassVar[dict[str, str]] = {"image": "third_person"}
    evaluation_episodes = bridge.EPISODES_PER_TASK

    def __init__(self, suite: SuiteSpec = bridge.SUITE, image_size: int = 64, render: bool = True):
        super().__init__(suite, image_size, render)
        model = self.mj_model
        self.arm = widowx.ArmIndices(
            joint_qpos_adr=tuple(int(model.jnt_qposadr[model.joint(name).id]) for name in widowx.JOINTS),
            tcp_body=self.tables.hand.body)
        self.home_joints = widowx.home_joints()
        goals = self.tables.goals
        self._source_body = np.asarray(goals.subject_body[:, 0])
        self._target_body = np.asarray(goals.target_body[:, 0])  # the basket itself for the basket's region
        self._initial_episodes = jax.jit(jax.vmap(self.reset_episode))
        self._episode_data = jax.jit(jax.vmap(lambda task_id, episode: self._data_from_layout(
            bridge.evaluation_layout(task_id, episode))))

    def _robot_xml(self) -> tuple[str, str, str, str]:
        arm, actuators = widowx.arm_xml()
        return "", arm, "", actuators

    def _hand_indices(self) -> HandIndices:
        model = self.mj_model
        return HandIndices(body=model.body("gripper").id, mocap=-1, qpos_adr=-1,
                           finger_qpos_adr=tuple(int(model.jnt_qposadr[model.joint(f"finger_{side}").id])
                                                 for side in ("left", "right")))

    def _place_robot(self, data: mjx.Data) -> mjx.Data:
        """The arm at `widowx.home_joints`, its servos holding there, fingers open."""
        home = jnp.asarray(self.home_joints, data.qpos.dtype)
        fingers = jnp.asarray(self.tables.hand.finger_qpos_adr)
        qpos = data.qpos.at[jnp.asarray(self.arm.joint_qpos_adr)].set(home).at[fingers].set(widowx.FINGER_OPEN)
        ctrl = jnp.concatenate([home, jnp.full((2,), widowx.FINGER_OPEN, home.dtype)]).astype(data.ctrl.dtype)
        return data.replace(qpos=qpos, ctrl=ctrl)

    def _apply_action(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        return widowx.apply_action(data, action, self.arm)

    def reset_episode(self, task_id: jax.Array, episode: jax.Array) -> State:
        """Evaluation episode ``episode`` (0..23) of task ``task_id`` (SimplerEnv's grids)."""
        task_id = jnp.asarray(task_id, jnp.int32)
        return self._reset_from_layout(bridge.evaluation_layout(task_id, episode), task_id)

    def initial_states(self, task_id: int, num: int = bridge.EPISODES_PER_TASK, seed: int = EVALUATION_SEED) -> State:
        """``num`` initial states of ``task_id``: with the evaluation seed, grid episodes 0..num-1 (at most 24);
        otherwise ``num`` fresh layouts drawn from ``seed``."""
        if seed != EVALUATION_SEED:
            return super().initial_states(task_id, num, seed)
        return self._initial_episodes(jnp.full((num,), task_id, jnp.int32), self._episode_numbers(task_id, num))

    def initial_data_batch(self, task_id: int, num: int = bridge.EPISODES_PER_TASK,
                           seed: int = EVALUATION_SEED) -> mjx.Data:
        """The physics inputs of `initial_states` before the forward pass (the grid episodes' under the evaluation
        seed), for another physics engine."""
        if seed != EVALUATION_SEED:
            return super().initial_data_batch(task_id, num, seed)
        return self._episode_data(jnp.full((num,), task_id, jnp.int32), self._episode_numbers(task_id, num))

    def _episode_numbers(self, task_id: int, num: int) -> jax.Array:
        """Grid episodes 0..num-1 of ``task_id``, after checking that the task has that many."""
        self.check_task_id(task_id)
        if num > bridge.EPISODES_PER_TASK:
            raise ValueError(f"the bridge suite has {bridge.EPISODES_PER_TASK} evaluation episodes per task, "
                             f"asked for {num} (another seed gives any number of fresh layouts)")
        return jnp.arange(num, dtype=jnp.int32)

    def object_state(self, data: mjx.Data) -> jax.Array:
        """`Env.object_state`, with every object and fixture parked off the table reported at `ABSENT_POSITION`
        (objects unrotated). A camera sees nothing of them; and since most things are parked in most tasks, their
        true position 2-3 m away would dominate the state's normalisation statistics, leaving the few centimetres
        that tell where the task's objects stand on the table a sliver of a normalised unit (a low-dim policy
        trained on the true positions grasped 6 cm beside the object)."""
        state = super().object_state(data)
        num_objects, num_fixtures = len(self.suite.objects), len(self.suite.fixtures)
        objects = state[:7 * num_objects].reshape(num_objects, 7)
        fixtures = state[7 * num_objects:7 * num_objects + 3 * num_fixtures].reshape(num_fixtures, 3)
        absent = jnp.asarray(ABSENT_POSITION, state.dtype)
        unrotated = jnp.concatenate([absent, jnp.asarray([1.0, 0.0, 0.0, 0.0], state.dtype)])
        objects = jnp.where((objects[:, 0] > PARKED_BEYOND_X)[:, None], unrotated, objects)
        fixtures = jnp.where((fixtures[:, 0] > PARKED_BEYOND_X)[:, None], absent, fixtures)
        return jnp.concatenate([objects.reshape(-1), fixtures.reshape(-1), state[7 * num_objects + 3 * num_fixtures:]])

    def goal_reached(self, data: mjx.Data, task_id: jax.Array) -> jax.Array:
        """SimplerEnv's success rule (`simpler_success`) for the task's source and target."""
        source = jnp.asarray(self._source_body)[task_id]
        target = jnp.asarray(self._target_body)[task_id]
        target_centre = data.xpos[target].at[2].add(jnp.asarray(bridge.TARGET_CENTRE_HEIGHT)[task_id])
        touches_target = predicates.bodies_in_contact(data, self.tables.geom_body, source, target)
        touches_other = touches_other_than(data, self.tables.geom_body, source, target)
        return simpler_success(data.xpos[source], jnp.asarray(bridge.SOURCE_HALF)[task_id], target_centre,
                               jnp.asarray(bridge.TARGET_HALF)[task_id], touches_target, touches_other)
