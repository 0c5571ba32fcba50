"""The Bridge suite: SimplerEnv's evaluation grids, its success rule on hand-placed states, the Table 2 format,
and (slow) the scripted experts and MJX against MuJoCo C on the same controls."""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from rotations import rotation_matrix

import envs
from envs import robot, widowx
from envs.bridge_env import simpler_success
from envs.suites import bridge
from mee_jax.evaluation.report import add_intervals, format_bridge_table

CORNERS = [(1, 1), (1, -1), (-1, -1), (-1, 1)]


def _episodes(task: int) -> list:
    return [bridge.evaluation_layout(jnp.int32(task), jnp.int32(k)) for k in range(bridge.EPISODES_PER_TASK)]


def _key(*values) -> tuple[int, ...]:
    """Positions and angles to 0.1 mm / 0.1 mrad, as integers (float32 and float64 values compare equal)."""
    return tuple(round(float(v) * 1e4) for v in np.concatenate([np.ravel(v) for v in values]))


@pytest.mark.parametrize("task, source, target_fixture", [(0, bridge.SPOON, bridge.TOWEL),
                                                          (1, bridge.CARROT, bridge.PLATE)])
def test_pick_place_grids_are_simplerenvs_corner_pairs_times_two_yaws(task, source, target_fixture):
    centre = np.array(bridge.WORKSPACE_CENTRE)
    expected = {_key(centre + 0.075 * np.array(a), centre + 0.075 * np.array(b), yaw)
                for a, b in itertools.permutations(CORNERS, 2) for yaw in (0.0, np.pi / 2)}
    found = {_key(np.asarray(layout.object_position[source, :2]), np.asarray(layout.fixture_position[target_fixture, :2]),
                  np.asarray(layout.object_yaw[source]))
             for layout in _episodes(task)}
    assert len(expected) == 24 and found == expected


def test_cube_grid_is_the_corner_pairs_of_a_5_and_a_10_cm_square():
    centre = np.array(bridge.WORKSPACE_CENTRE)
    expected = {_key(centre + side / 2 * np.array(a), centre + side / 2 * np.array(b))
                for side in (0.05, 0.10) for a, b in itertools.permutations(CORNERS, 2)}
    layouts = _episodes(2)
    found = {_key(np.asarray(layout.object_position[bridge.GREEN_CUBE, :2]),
                  np.asarray(layout.object_position[bridge.YELLOW_CUBE, :2])) for layout in layouts}
    assert len(expected) == 24 and found == expected
    for layout in layouts:  # both cubes rest on the table (3 cm cubes)
        np.testing.assert_allclose(layout.object_position[[bridge.GREEN_CUBE, bridge.YELLOW_CUBE], 2],
                                   bridge.CUBE_HALF + 0.001, atol=1e-6)


def test_eggplant_grid_is_8_positions_times_3_yaws_with_the_basket_in_the_sink():
    expected = {_key((x, y), yaw) for x in bridge.EGGPLANT_X for y in bridge.EGGPLANT_Y for yaw in bridge.EGGPLANT_YAW}
    layouts = _episodes(3)
    found = {_key(np.asarray(layout.object_position[bridge.EGGPLANT, :2]),
                  np.asarray(layout.object_yaw[bridge.EGGPLANT])) for layout in layouts}
    assert len(expected) == 24 and found == expected
    for layout in layouts:
        np.testing.assert_allclose(layout.fixture_position[bridge.BASKET, :2], bridge.SINK_CENTRE, atol=1e-6)
        np.testing.assert_allclose(layout.fixture_position[bridge.SINK, :2], bridge.SINK_CENTRE, atol=1e-6)


def test_unused_objects_and_fixtures_are_parked_off_the_table():
    for task in range(4):
        layout = bridge.evaluation_layout(jnp.int32(task), jnp.int32(5))
        used_objects = {0: [bridge.SPOON], 1: [bridge.CARROT], 2: [bridge.GREEN_CUBE, bridge.YELLOW_CUBE],
                        3: [bridge.EGGPLANT]}[task]
        used_fixtures = {0: [bridge.TOWEL], 1: [bridge.PLATE], 2: [], 3: [bridge.SINK, bridge.BASKET]}[task]
        for k in range(len(bridge.OBJECTS)):
            assert (abs(float(layout.object_position[k, 0])) < 0.5) == (k in used_objects)
        for k in range(len(bridge.FIXTURES)):
            assert (abs(float(layout.fixture_position[k, 0])) < 0.5) == (k in used_fixtures)


def test_the_datasets_add_three_distractor_tasks_in_a_long_tailed_mix():
    """The training definition keeps the four evaluated tasks as tasks 0-3 and adds three distractors; each
    task's demonstrations are its share of --demos-per-task (hand-computed), at least 2; a distractor's layout
    places its own source and target and parks the rest."""
    training = envs.suite_spec("bridge", training_tasks=True)
    assert training.instructions[:4] == envs.suite_instructions("bridge")
    assert training.instructions[4:] == ["put the carrot on the towel", "put the spoon on the plate",
                                         "put the eggplant on the towel"]
    # Shares 0.5, 0.6, 0.25, 0.35, 1, 0.8, 0.3.
    assert [training.demos_of_task(t, 100) for t in range(7)] == [50, 60, 25, 35, 100, 80, 30]
    assert [training.demos_of_task(t, 4) for t in range(7)] == [2, 2, 2, 2, 4, 3, 2]  # 1.0, 1.4, 1.2 -> 2
    assert envs.suite_spec("bridge").demo_shares is None and envs.make("bridge", render=False).num_tasks == 4
    for task, source, fixture in ((4, bridge.CARROT, bridge.TOWEL), (5, bridge.SPOON, bridge.PLATE),
                                  (6, bridge.EGGPLANT, bridge.TOWEL)):
        layout = bridge.sample_layout(jax.random.key(task), jnp.int32(task))
        on_table_objects = [k for k in range(len(bridge.OBJECTS)) if abs(float(layout.object_position[k, 0])) < 0.5]
        on_table_fixtures = [k for k in range(len(bridge.FIXTURES))
                             if abs(float(layout.fixture_position[k, 0])) < 0.5]
        assert on_table_objects == [source] and on_table_fixtures == [fixture]


def test_parked_things_are_observed_at_the_workspace_centre_and_the_rest_where_they_are():
    """object_state: the carrot and the plate of Put Carrot where MuJoCo puts them (mj_forward on the same
    qpos), everything parked at (-0.12, 0, 0) with the identity quaternion."""
    env = _bridge_env()
    state = env.initial_states(1, 1)
    model, data = env.mj_model, mujoco.MjData(env.mj_model)
    data.qpos[:] = np.asarray(state.data.qpos[0])
    data.mocap_pos[:] = np.asarray(state.data.mocap_pos[0])
    data.mocap_quat[:] = np.asarray(state.data.mocap_quat[0])
    mujoco.mj_forward(model, data)
    observed = dict(zip([name for name, _ in env.object_state_layout],
                        np.split(np.asarray(state.obs["object_state"][0]),
                                 np.cumsum([size for _, size in env.object_state_layout])[:-1])))
    np.testing.assert_allclose(observed["carrot/position"], data.body("carrot").xpos, atol=1e-5)
    np.testing.assert_allclose(observed["plate/position"], data.body("plate").xpos, atol=1e-5)
    for name in ("spoon", "green_cube", "yellow_cube", "eggplant"):
        np.testing.assert_allclose(observed[f"{name}/position"], [-0.12, 0.0, 0.0], atol=1e-7)
        np.testing.assert_array_equal(observed[f"{name}/quaternion"], [1.0, 0.0, 0.0, 0.0])
    for name in ("towel", "sink", "basket"):
        np.testing.assert_allclose(observed[f"{name}/position"], [-0.12, 0.0, 0.0], atol=1e-7)


# ------------------------------------------------------------------------------------------- success rule
CARROT = np.array(bridge.CARROT_HALF)
PLATE = np.array([bridge.PLATE_RADIUS, bridge.PLATE_RADIUS, bridge.PLATE_HALF_HEIGHT])


def _success(offset, touches_target=True, touches_other=False) -> bool:
    """A carrot whose bounding-box centre is ``offset`` from the plate's."""
    plate_centre = np.array([0.1, -0.2, bridge.PLATE_HALF_HEIGHT])
    return bool(simpler_success(jnp.asarray(plate_centre + np.asarray(offset)), jnp.asarray(CARROT),
                                jnp.asarray(plate_centre), jnp.asarray(PLATE), jnp.asarray(touches_target),
                                jnp.asarray(touches_other)))


def test_simpler_success_on_hand_placed_states():
    resting = PLATE[2] + CARROT[2]  # the carrot lying on the plate: boxes touching
    half_diagonal = np.hypot(PLATE[0], PLATE[1])  # 0.0990
    assert _success((0.0, 0.0, resting))
    assert _success((0.06, 0.06, resting))  # 8.5 cm off centre: inside the half diagonal + 3 mm
    assert _success((half_diagonal + 0.0025, 0.0, resting))
    assert not _success((half_diagonal + 0.0035, 0.0, resting))
    assert _success((0.0, 0.0, resting + 0.0195))  # a 2 cm gap is allowed ...
    assert not _success((0.0, 0.0, resting + 0.0205))  # ... not more
    assert not _success((0.0, 0.0, -0.001))  # below the plate's centre
    assert not _success((0.0, 0.0, resting), touches_target=False)  # held above, not resting on it
    assert not _success((0.0, 0.0, resting), touches_other=True)  # also touching the table or the fingers


def test_bridge_table_has_table_2s_columns_with_wilson_intervals():
    tasks = [{"instruction": text, "successes": s, "trials": 24, "success_rate": s / 24}
             for text, s in zip(bridge.SUITE.instructions, (24, 12, 0, 6))]
    report = add_intervals({"suites": {"bridge": {"success_rate": 42 / 96, "tasks": tasks}}, "average": 42 / 96})
    table = format_bridge_table({"MSE": report})
    header, _, row = table.splitlines()
    assert header.split()[1:] == ["Put", "Spoon", "Put", "Carrot", "Stack", "Cube", "Put", "Eggplant", "Avg"]
    # Wilson 95% for 12/24: centre (0.5 + 1.92/48)/(1 + 3.84/24) = 0.5, half 1.96·sqrt(1/96 + 3.84/2304)/1.16.
    half = 1.959964 * np.sqrt(0.25 / 24 + 1.959964**2 / (4 * 24**2)) / (1 + 1.959964**2 / 24)
    assert f"50.0 [{100 * (0.5 - half):4.1f}–{100 * (0.5 + half):5.1f}]" in row
    assert row.split()[1] == "100.0" and "43.8 [" in row  # 42/96 = 43.75%


def test_the_bridge_env_is_the_arm_at_5_hz_with_one_camera():
    env = envs.make("bridge", render=False)
    assert env.control_dt == 0.2 and env.substeps == 40 and env.max_steps == 120
    assert list(env.cameras) == ["image"] and env.num_tasks == 4 and env.evaluation_episodes == 24
    assert env.instructions == ["put the spoon on the towel", "put carrot on plate",
                                "stack the green block on the yellow block", "put eggplant into yellow basket"]
    model = env.mj_model
    # Only the palm and finger pads of the arm collide (primitive, filtered contacts).
    arm_bodies = {model.body(f"wx_{name}_link").id for name in widowx.JOINTS}
    colliding = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(model.ngeom)
                 if model.geom_bodyid[g] in arm_bodies | {model.body("gripper").id, model.body("finger_left").id,
                                                          model.body("finger_right").id}
                 and (model.geom_contype[g] or model.geom_conaffinity[g])}
    assert colliding == {"palm", "finger_left", "finger_right"}
    with pytest.raises(ValueError, match="24 evaluation episodes per task, asked for 25"):
        env.initial_states(0, 25)


# ------------------------------------------------------------------------------------------- grasps (MuJoCo C)
LIFT_HEIGHT = 0.1
CLOSE_SECONDS = 1.0  # the expert's close wait (envs.primitives.CLOSE_STEPS control steps of 0.2 s)


@functools.cache
def _bridge_env(training_tasks: bool = False):
    return envs.make("bridge", render=False, training_tasks=training_tasks)


_solve_ik = jax.jit(functools.partial(widowx.solve_ik, iterations=100))


@pytest.mark.parametrize("task", range(4))
def test_closing_fingers_hold_each_source_object_through_a_lift(task):
    """MuJoCo C, no expert: the TCP put at the task's grasp point (the source's centre + its grasp height, the
    fingers across its grasp axis), the fingers closed for the expert's close wait, then the TCP raised 10 cm:
    the object comes up with it. (Fingers that close too fast tunnel into a thin object's side until the contact
    resolves through its top face, and the pads ride up onto it: `widowx.FINGER_DAMPING`.)"""
    env = _bridge_env()
    model = env.mj_model
    data = mujoco.MjData(model)
    initial = env.initial_data_batch(task, 1)
    for name in ("qpos", "ctrl", "mocap_pos", "mocap_quat"):
        getattr(data, name)[:] = np.asarray(getattr(initial, name)[0])
    mujoco.mj_forward(model, data)
    source = int(env.tables.goals.subject_body[task, 0])
    subject = int(env.tables.goals.subject[task, 0])
    grasp_axis = data.xmat[source].reshape(3, 3)[:, int(env.tables.grasps.axis[subject])]
    down = widowx.robot_pointing_down(float(np.arctan2(grasp_axis[1], grasp_axis[0])))
    grasp = data.xpos[source] + np.array([0.0, 0.0, float(env.tables.grasps.height[subject])])
    arm = list(env.arm.joint_qpos_adr)

    def servo_to(position: np.ndarray, seconds: float) -> None:
        joints = _solve_ik(jnp.asarray(data.qpos[arm], jnp.float32), jnp.asarray(position, jnp.float32),
                           jnp.asarray(down, jnp.float32))
        data.ctrl[:6] = np.asarray(joints)
        for _ in range(round(seconds / model.opt.timestep)):
            mujoco.mj_step(model, data)

    servo_to(grasp + np.array([0.0, 0.0, 0.05]), 0.6)
    servo_to(grasp, 0.6)
    start_height = float(data.xpos[source][2])
    data.ctrl[6:] = widowx.FINGER_CLOSED_TARGET
    servo_to(grasp, CLOSE_SECONDS)
    servo_to(grasp + np.array([0.0, 0.0, LIFT_HEIGHT]), 1.0)
    assert data.xpos[source][2] - start_height > LIFT_HEIGHT - 0.01, (task, data.xpos[source])


# ------------------------------------------------------------------------------------------- slow tier


EXPERT_GRID_EPISODES = (0, 13)  # corner pair 0→1 (spoon, carrot: yaw 0; cubes: 5 cm), 0→2 (yaw π/2; 10 cm)
EXPERT_FRESH_EPISODES = 2


@functools.cache
def _expert():
    """The bridge env of the training tasks (the four evaluated, then the distractors) and its scripted expert,
    built once so the C rollout's jitted steps compile once."""
    from envs import experts

    env = _bridge_env(training_tasks=True)
    return env, experts.expert_policy(env)


@pytest.mark.slow
@pytest.mark.parametrize("task", range(7))
def test_expert_succeeds_under_mujoco_c(task):
    """The scripted expert, MuJoCo C physics: two grid episodes and two fresh layouts (seed 1) of the task (the
    four evaluated ones and the three distractors the datasets add) in one batch, each ending in SimplerEnv's
    success within the 120-step limit."""
    from envs import physics

    env, policy = _expert()
    grid = physics.initial_states(env, task, max(EXPERT_GRID_EPISODES) + 1, physics="c")
    parts = [jax.tree.map(lambda x: x[np.array(EXPERT_GRID_EPISODES)], grid),
             physics.initial_states(env, task, EXPERT_FRESH_EPISODES, seed=1, physics="c")]
    initial = jax.tree.map(lambda *arrays: jnp.concatenate(arrays), *parts)
    result = physics.rollout_function("c")(env, policy, initial, env.max_steps, jax.random.PRNGKey(0))
    assert np.all(np.asarray(result.success)), np.asarray(result.success)


@pytest.mark.slow
def test_experts_succeed_and_mjx_follows_mujoco_c_on_the_same_controls():
    """Expert episodes in MJX (grid episode 0 of Put Carrot, Stack Cube and Put Eggplant; Put Spoon is asserted
    under MuJoCo C above; every grid episode of every task under MJX is in docs/bridge.md); then MuJoCo C replays
    the first control steps of each from the same initial state with the controller's own joint targets, and the
    TCP follows the same path (before any contact, the two simulators differ only numerically). One episode per
    task keeps the MJX batch, whose cost on a CPU grows with it, small."""
    from envs import experts
    from envs.rollout import rollout

    env = envs.make("bridge", render=False)
    episodes = (0,)
    states = [jax.tree.map(lambda x: x[np.array(episodes)], env.initial_states(task, 24)) for task in (1, 2, 3)]
    initial = jax.tree.map(lambda *parts: jnp.concatenate(parts), *states)
    result = rollout(env, experts.expert_policy(env), initial, env.max_steps, jax.random.PRNGKey(0), record=True)
    assert np.all(np.asarray(result.success)), np.asarray(result.success)

    model = env.mj_model
    data = mujoco.MjData(model)
    tcp, arm = env.tables.hand.body, list(env.arm.joint_qpos_adr)
    steps = 6
    for k in range(len(episodes) * 3):
        data.qpos[:] = np.asarray(initial.data.qpos[k])
        data.qvel[:] = 0.0
        data.ctrl[:] = np.asarray(initial.data.ctrl[k])
        mujoco.mj_forward(model, data)
        for t in range(steps):
            action = np.asarray(result.trajectory["action"][k, t])
            mjx_tcp = np.asarray(result.trajectory["state"][k, t, :3])
            np.testing.assert_allclose(data.xpos[tcp], mjx_tcp, atol=3e-3)
            target_position = data.xpos[tcp] + robot.POSITION_SCALE * action[:3]
            target_rotation = rotation_matrix(robot.ROTATION_SCALE * action[3:6]) @ data.xmat[tcp].reshape(3, 3)
            joints = np.asarray(widowx.solve_ik(jnp.asarray(data.qpos[arm], jnp.float32),
                                                jnp.asarray(target_position, jnp.float32),
                                                jnp.asarray(target_rotation, jnp.float32)))
            grip = action[6]  # the expert's actions are in [-1, 1] already
            fingers = widowx.FINGER_OPEN * (1 - grip) / 2 + widowx.FINGER_CLOSED_TARGET * (1 + grip) / 2
            data.ctrl[:] = np.concatenate([joints, [fingers, fingers]])
            for _ in range(env.substeps):
                mujoco.mj_step(model, data)
