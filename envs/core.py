"""The environment: one suite's MJCF model in MJX, with pure ``reset``/``step`` in the brax/Playground style.

``State`` is a pytree; every function here is jit/vmap-able. The task id is data (``State.info["task_id"]``),
so one compiled program serves all tasks of a suite.

Control: 20 Hz (``Env.control_dt``; the Bridge suite's arm, `envs.bridge_env`, 5 Hz); each ``step`` applies the action
(see `envs.robot`) and runs ``substeps`` physics steps.
Observations (``State.obs``): ``state`` (8,) float32 proprioception; ``object_state`` (O·7 + F·3 + A,) float32, what
a camera could reveal of the scene (see `Env.object_state_layout`); and, unless ``render=False``, ``image`` and
``wrist_image`` (H, W, 3) uint8. Everything else (velocities, contacts, the expert's targets) lives in
``State.data`` (the full MJX physics state) for scripted experts and predicates, never in obs.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import camera, predicates, robot, rotations, scene
from envs.suites.base import Layout, SuiteSpec
from envs.tables import HandIndices, SuiteTables, build_tables

CONTROL_DT = 0.05
PHYSICS_DT = 0.005
EVALUATION_SEED = 0
# An action: end-effector displacement (3), rotation (3) and the gripper command (1).
ACTION_DIM = 7
# Divergence bound (m/s for slide and free-joint linear dofs, rad/s for hinge and angular ones), ~5× the fastest
# ordinary motion seen: in MJX random-action runs a control step's largest |qvel| has median ~8 (the gripper
# turning), 99.9th percentile 17–35, and brief spikes up to 190 (one step in 28,800, Goal; MuJoCo C on the same
# scenes peaks at ~30); bench/results/physics_stability_cpu.md. A blow-up grows ~2× per control step, so it passes
# the bound within a few steps of its start, long before values stop being finite.
MAX_SPEED = 1000.0


def diverged(qpos: jax.Array, max_speed: jax.Array) -> jax.Array:
    """Whether a control step's physics diverged: its largest |qvel| passed ``MAX_SPEED`` (NaN included) or a
    joint position is not finite. ``qpos`` (nq,), ``max_speed`` scalar -> bool scalar."""
    return ~(max_speed <= MAX_SPEED) | ~jnp.all(jnp.isfinite(qpos))  # NaN fails the <=


def _check_action_shape(action: jax.Array) -> None:
    """One environment's action is (7,), a ``ValueError`` otherwise (its shape is known even under jit)."""
    if jnp.shape(action) != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},) (one environment; vmap for a batch), "
                         f"got shape {jnp.shape(action)}")


def _check_count(num: int) -> None:
    """A number of initial states is an integer >= 1."""
    if not isinstance(num, (int, np.integer)) or isinstance(num, bool) or num < 1:
        raise ValueError(f"num must be an integer >= 1 (initial states), got {num!r}")


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=["data", "obs", "reward", "done", "info"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class State:
    """One environment's state (add leading axes when batched).

    ``info``: ``success`` bool, ``step`` int32 (control steps taken), ``task_id`` int32, ``invalid_action`` bool
    (the last action had a NaN/inf and was replaced by a no-op), ``invalid_actions`` int32 (how many of the
    episode's actions were), ``physics_error`` bool (the simulation diverged:
    a velocity passed ``MAX_SPEED`` at some physics step, or a value stopped being finite; the state stays the last
    good one and the episode ends), ``max_speed`` float32 (the largest |qvel| component over the last control
    step's physics steps; inf if it was not finite), ``gripper_command`` float32 (last valid gripper action, the
    no-op's gripper value),
    ``invalid_task`` bool (a traced ``task_id`` outside the suite was passed to ``reset``).
    """

    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    info: dict[str, jax.Array]

    def replace(self, **changes) -> State:
        return dataclasses.replace(self, **changes)


class Env:
    """A task suite as an environment. Build with `envs.make`.

    ``tables`` (`envs.tables.SuiteTables`): the suite's goals, objects, grasps and joints as arrays, with the
    model ids that reset, step, the predicates and the scripted expert index.
    """

    control_dt: float = CONTROL_DT
    # How many fixed evaluation episodes a task has (None: as many as asked, drawn from the evaluation seed).
    evaluation_episodes: int | None = None
    # Observation key -> MJCF camera name.
    camera_names: ClassVar[dict[str, str]] = {"image": "agentview", "wrist_image": "wrist"}

    def __init__(self, suite: SuiteSpec, image_size: int = 64, render: bool = True):
        # 0 gave 0×0 images after a minute of model building, -5 a TypeError at the first reset.
        if not isinstance(image_size, (int, np.integer)) or isinstance(image_size, bool) or image_size < 1:
            raise ValueError(f"image_size must be an integer >= 1 (camera pixels), got {image_size!r}")
        """``render=False``: the cameras are never rendered, and observations have no image keys (low-dim
        policies and the privileged expert need none)."""
        self.suite = suite
        self.image_size = image_size
        self.render_images = render
        mocap, gripper, equality, actuators = self._robot_xml()
        self.mjcf = scene.assemble(
            suite.name, suite.static_xml + "".join(f.xml for f in suite.fixtures),
            "".join(o.xml for o in suite.objects), gripper, mocap, equality, actuators, PHYSICS_DT)
        self.mj_model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.substeps = round(self.control_dt / PHYSICS_DT)

        # Every id and table the reset, the predicates and the expert index inside jit (envs.tables).
        self.tables: SuiteTables = build_tables(suite, self.mj_model, self._hand_indices())
        self.cameras = {key: camera.Camera.from_model(self.mj_model, name, image_size, image_size)
                        for key, name in self.camera_names.items()}
        self.scene_geoms = camera.SceneGeoms.from_model(self.mj_model)
        self._initial_states = jax.jit(jax.vmap(self.reset))
        self._initial_data = jax.jit(jax.vmap(self.initial_data))

    # ------------------------------------------------------------------------------------------- public API
    @property
    def instructions(self) -> list[str]:
        return self.suite.instructions

    @property
    def object_state_layout(self) -> list[tuple[str, int]]:
        """(name, size) of each field of ``obs["object_state"]``, in order: every free object's position (3) and
        orientation quaternion (4, sign with w ≥ 0) in the suite's object order, every fixture's position (3)
        (fixtures are placed per episode too), and every articulation's joint position (1)."""
        return ([field for o in self.suite.objects for field in ((f"{o.name}/position", 3),
                                                                 (f"{o.name}/quaternion", 4))]
                + [(f"{f.name}/position", 3) for f in self.suite.fixtures]
                + [(f"{a.joint}/qpos", 1) for a in self.suite.articulations])

    @property
    def object_state_dim(self) -> int:
        return sum(size for _, size in self.object_state_layout)

    @property
    def max_steps(self) -> int:
        return self.suite.max_steps

    @property
    def num_tasks(self) -> int:
        return len(self.suite.tasks)

    def check_task_id(self, task_id) -> None:
        """Raises ``ValueError`` naming the value unless a concrete ``task_id`` (Python/NumPy int, concrete
        array, any shape) is an integer in ``[0, num_tasks)``. A traced one (under jit/vmap) has no value to check
        here; ``reset`` flags it in ``info["invalid_task"]`` instead. (Indexing the task tables with an id outside
        the suite would clamp or wrap it: the episode would silently be another task's.)"""
        if isinstance(task_id, jax.core.Tracer):
            return
        values = np.asarray(task_id)
        if values.dtype.kind not in "iu":
            raise ValueError(f"task_id must be an integer, got {task_id!r} ({values.dtype})")
        outside = values[(values < 0) | (values >= self.num_tasks)]
        if outside.size:
            raise ValueError(f"task_id {int(outside.flat[0])} is outside the {self.suite.name!r} suite, whose tasks "
                             f"are 0..{self.num_tasks - 1}")

    def reset(self, rng: jax.Array, task_id: jax.Array) -> State:
        """A fresh episode of task ``task_id`` with a layout drawn from ``rng``.

        A concrete ``task_id`` outside the suite is a ``ValueError`` (``check_task_id``); a traced one sets
        ``info["invalid_task"]`` (the episode is then meaningless: the tables clamp the id).
        """
        self.check_task_id(task_id)
        task_id = jnp.asarray(task_id, jnp.int32)
        return self.start_episode(mjx.forward(self.mjx_model, self.initial_data(rng, task_id)), task_id)

    def initial_data(self, rng: jax.Array, task_id: jax.Array) -> mjx.Data:
        """The physics inputs of a fresh episode (joint positions, mocap targets, controls) before the forward
        pass: `reset` without its physics call, so that another physics engine can run that call."""
        return self._data_from_layout(self.suite.sample_layout(rng, task_id))

    def _data_from_layout(self, layout: Layout) -> mjx.Data:
        """The physics inputs, before the forward pass, of the scene placed as ``layout`` says."""
        return self._place_robot(self._place_scene(mjx.make_data(self.mjx_model), layout))

    def _reset_from_layout(self, layout: Layout, task_id: jax.Array) -> State:
        """A fresh episode of task ``task_id`` (int32) with the scene placed as ``layout`` says."""
        return self.start_episode(mjx.forward(self.mjx_model, self._data_from_layout(layout)), task_id)

    def start_episode(self, data: mjx.Data, task_id: jax.Array) -> State:
        """The first `State` of an episode of ``task_id`` whose physics state ``data`` is after its forward pass."""
        info = {
            "success": jnp.zeros((), bool),
            "step": jnp.zeros((), jnp.int32),
            "task_id": task_id,
            "invalid_action": jnp.zeros((), bool),
            "invalid_actions": jnp.zeros((), jnp.int32),
            "physics_error": jnp.zeros((), bool),
            "max_speed": jnp.zeros((), jnp.float32),
            "gripper_command": jnp.full((), -1.0, jnp.float32),
            "invalid_task": (task_id < 0) | (task_id >= self.num_tasks),
        }
        return State(data, self._observe(data), jnp.zeros(()), jnp.zeros((), bool), info)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (``control_dt``) with a (7,) action in [-1, 1] (clipped; non-finite -> no-op).

        An action of another shape is a ``ValueError`` (its shape is known even under jit): broadcast, a (5,)
        action failed deep inside the physics, and a (1,) one would have moved every joint alike."""
        _check_action_shape(action)
        data, action, invalid = self.command(state, action)
        data, max_speed = self._simulate(data)
        physics_error = diverged(data.qpos, max_speed)
        # A diverged simulation keeps its last good state, so neither runaway nor non-finite values reach
        # observations, predicates or batch mates.
        data = jax.tree.map(lambda new, old: jnp.where(physics_error, old, new), data, state.data)
        return self.conclude_step(state, data, max_speed, physics_error, action, invalid)

    def command(self, state: State, action: jax.Array) -> tuple[mjx.Data, jax.Array, jax.Array]:
        """The first part of `step`, before the physics: (the physics state with the action's mocap target and
        finger controls, the sanitised (7,) action, whether the given one was invalid)."""
        _check_action_shape(action)
        action, invalid = robot.sanitize_action(jnp.asarray(action, jnp.float32), state.info["gripper_command"])
        return self._apply_action(state.data, action), action, invalid

    def conclude_step(self, state: State, data: mjx.Data, max_speed: jax.Array, physics_error: jax.Array,
                      action: jax.Array, invalid: jax.Array) -> State:
        """The last part of `step`, after the physics: success, done, info and observations of ``data`` (already
        the previous state where ``physics_error``), from the previous ``state`` and `command`'s outputs."""
        success = self.goal_reached(data, state.info["task_id"])
        step = state.info["step"] + 1
        done = success | physics_error | (step >= self.max_steps)
        invalid_actions = state.info["invalid_actions"] + invalid.astype(jnp.int32)
        info = dict(state.info, success=success, step=step, invalid_action=invalid, invalid_actions=invalid_actions,
                    physics_error=physics_error,
                    max_speed=jnp.where(jnp.isnan(max_speed), jnp.inf, max_speed), gripper_command=action[6])
        return State(data, self._observe(data), success.astype(jnp.float32), done, info)

    def initial_states(self, task_id: int, num: int = 50, seed: int = EVALUATION_SEED) -> State:
        """``num`` initial states of task ``task_id``, batched; a pure function of (task_id, num, seed)."""
        _check_count(num)
        return self._initial_states(self._layout_keys(task_id, num, seed), jnp.full((num,), task_id, jnp.int32))

    def initial_data_batch(self, task_id: int, num: int = 50, seed: int = EVALUATION_SEED) -> mjx.Data:
        """The physics inputs (before the forward pass) of `initial_states` (task_id, num, seed), batched: the
        same layouts, for another physics engine to run the forward pass (`envs.physics.initial_states`)."""
        _check_count(num)
        return self._initial_data(self._layout_keys(task_id, num, seed), jnp.full((num,), task_id, jnp.int32))

    def _layout_keys(self, task_id: int, num: int, seed: int) -> jax.Array:
        """The (num,) keys of `initial_states`' layouts (of a checked ``task_id``)."""
        self.check_task_id(task_id)
        return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), task_id), num)

    # ------------------------------------------------------------------------------------------- internals
    def _robot_xml(self) -> tuple[str, str, str, str]:
        """(mocap, robot body, equality, actuators) MJCF fragments of the robot: the floating gripper."""
        return robot.gripper_xml()

    def _hand_indices(self) -> HandIndices | None:
        """Where the robot's hand is in the model; None = the floating gripper's names (`build_tables`)."""
        return None

    def _place_scene(self, data: mjx.Data, layout: Layout) -> mjx.Data:
        """``data`` with the objects, fixtures and articulations where ``layout`` (`Layout`) puts them."""
        joints = self.tables.joints
        qpos = jnp.asarray(self.mj_model.qpos0)
        object_pose = jnp.concatenate([layout.object_position, rotations.yaw_quat(layout.object_yaw)], axis=1)
        qpos = qpos.at[jnp.asarray(self.tables.objects.qpos_adr)[:, None] + jnp.arange(7)].set(object_pose)
        if self.tables.num_joints:
            qpos = qpos.at[jnp.asarray(joints.placement_qpos_adr)].set(
                layout.fixture_position[jnp.asarray(joints.placement_fixture), :2])
        if layout.joint_position is not None:
            qpos = qpos.at[jnp.asarray(joints.qpos_adr)].set(layout.joint_position)
        return data.replace(qpos=qpos, mocap_pos=data.mocap_pos.at[self.tables.fixture_mocap].set(
            layout.fixture_position))

    def _place_robot(self, data: mjx.Data) -> mjx.Data:
        """``data`` with the floating gripper (and its mocap target) at home, pointing down, fingers open."""
        hand = self.tables.hand
        home = jnp.concatenate([jnp.asarray(robot.HOME_POSITION), jnp.asarray(robot.POINTING_DOWN)])
        qpos = data.qpos.at[hand.qpos_adr:hand.qpos_adr + 7].set(home)
        qpos = qpos.at[jnp.asarray(hand.finger_qpos_adr)].set(robot.FINGER_OPEN)
        return data.replace(qpos=qpos, mocap_pos=data.mocap_pos.at[hand.mocap].set(home[:3]),
                            mocap_quat=data.mocap_quat.at[hand.mocap].set(home[3:]),
                            ctrl=jnp.full_like(data.ctrl, robot.FINGER_OPEN))

    def _apply_action(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        """``data`` with the robot's commands for a (clipped, finite) (7,) action (`envs.robot.apply_action`)."""
        return robot.apply_action(data, action, self.tables.hand.body, self.tables.hand.mocap)

    def _simulate(self, data: mjx.Data) -> tuple[mjx.Data, jax.Array]:
        """``substeps`` physics steps; also the largest |qvel| component seen after any of them (NaN if one was
        NaN), so a blow-up inside a control step is seen even if the last physics step looks calmer."""
        def physics_step(_, carry):
            data, speed = carry
            data = mjx.step(self.mjx_model, data)
            return data, jnp.maximum(speed, jnp.max(jnp.abs(data.qvel)))  # jnp.maximum propagates NaN

        return jax.lax.fori_loop(0, self.substeps, physics_step, (data, jnp.zeros((), data.qvel.dtype)))

    @property
    def num_goals(self) -> int:
        """The goals per task in the tables (padding included): the most of any task of the suite."""
        return self.tables.num_goals

    def goal_reached(self, data: mjx.Data, task_id: jax.Array) -> jax.Array:
        """The task's success predicate on ``data`` (bool scalar): the conjunction of its goals."""
        return jnp.all(jnp.stack([self.predicate(data, task_id, g) for g in range(self.num_goals)]))

    def predicate(self, data: mjx.Data, task_id: jax.Array, goal: int) -> jax.Array:
        """Whether goal ``goal`` of task ``task_id`` holds in ``data`` (padding goals always hold)."""
        return predicates.goal_holds(self.tables, data, task_id, goal)

    def object_state(self, data: mjx.Data) -> jax.Array:
        """(object_state_dim,) float32: object poses, fixture positions, joint positions (`object_state_layout`)."""
        bodies = self.tables.objects.body
        quat = data.xquat[bodies]
        quat = jnp.where(quat[:, :1] < 0, -quat, quat)  # q and -q are one rotation: keep w >= 0
        objects = jnp.concatenate([data.xpos[bodies], quat], axis=1).reshape(-1)
        fixtures = data.mocap_pos[self.tables.fixture_mocap].reshape(-1)
        joints = data.qpos[self.tables.joints.qpos_adr]
        return jnp.concatenate([objects, fixtures, joints]).astype(jnp.float32)

    def _observe(self, data: mjx.Data) -> dict[str, jax.Array]:
        obs = {"state": robot.proprioception(data, self.tables.hand.body, self.tables.hand.finger_qpos_adr),
               "object_state": self.object_state(data)}
        if self.render_images:
            obs |= {name: camera.render(self.scene_geoms, cam, data) for name, cam in self.cameras.items()}
        return obs
