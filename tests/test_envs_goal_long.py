"""The Goal and Long suites: registry and task tables, articulated fixtures (placement, joints, predicates on
hand-built states, a push in MuJoCo C), and the experts in MJX on representative tasks.

Compiling an MJX program costs tens of seconds on a small CPU: each suite compiles one initial-state program and
one expert rollout (one batch holding one initial state of each representative task), shared by the tests.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import experts
from envs.rollout import rollout
from envs.suites import kitchen
from envs.suites.base import NO_GOAL, placement_joints

GOAL_TASKS = (0, 3, 5, 7)  # open a drawer; open a drawer and put the bowl in; push the plate; turn the knob
LONG_TASKS = (2, 3, 6)  # knob then place; place in a drawer then close it; place in the microwave then close it


def _first_states(env, tasks):
    """One initial state (the first of the evaluation set) of each task, batched."""
    return jax.tree.map(lambda *parts: jnp.concatenate(parts), *[env.initial_states(t, 1) for t in tasks])


@pytest.fixture(scope="module")
def goal_start(goal_env):
    return _first_states(goal_env, GOAL_TASKS)


@pytest.fixture(scope="module")
def long_start(long_env):
    return _first_states(long_env, LONG_TASKS)


def _body(env, name):
    return mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)


def _qpos_adr(env, joint):
    return env.mj_model.jnt_qposadr[mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_JOINT, joint)]


# ----------------------------------------------------------------------------------------------- tables
def test_registry_and_task_tables(goal_env, long_env):
    assert {"goal", "long"} <= set(envs.SUITES)
    assert goal_env.max_steps == 300 and long_env.max_steps == 520
    for env in (goal_env, long_env):
        assert env.num_tasks == 10 and len(set(env.instructions)) == 10
        assert max(len(i.split()) for i in env.instructions) <= 20  # the tokenizer keeps 25 tokens
        assert env.tables.goals.kind.shape == (10, 2)
    assert (long_env.tables.goals.kind != NO_GOAL).all()  # every Long task is a conjunction of two goals
    assert (goal_env.tables.goals.kind != NO_GOAL).sum() == 11  # one Goal task has two ("open the top drawer and ...")


# ----------------------------------------------------------------------------------------------- fixtures
@pytest.mark.slow
def test_moving_parts_stand_at_their_fixture(goal_env, goal_start):
    """MJX poses a mocap body's children from the model, so the drawers and the knob are world bodies placed by
    their placement joints: at reset they must sit exactly where their fixture's mocap body is."""
    xpos = np.asarray(goal_start.data.xpos)
    cabinet, stove = xpos[:, _body(goal_env, "cabinet")], xpos[:, _body(goal_env, "stove")]
    assert np.abs(cabinet[:, :2]).max() > 0.1  # the cabinet is not at the origin
    for drawer in kitchen.DRAWERS:
        np.testing.assert_allclose(xpos[:, _body(goal_env, f"drawer_{drawer}")], cabinet, atol=1e-6)
    knob_offset = np.array([*kitchen.KNOB_POSITION, kitchen.STOVE_TOP])
    np.testing.assert_allclose(xpos[:, _body(goal_env, "stove_knob")], stove + knob_offset, atol=1e-6)


@pytest.mark.slow
def test_long_tasks_start_with_their_joints_and_park_unused_fixtures(long_env, long_start):
    qpos, xpos = np.asarray(long_start.data.qpos), np.asarray(long_start.data.xpos)
    # LONG_TASKS = (2, 3, 6): the bottom drawer starts open in task 3, the microwave door in task 6.
    np.testing.assert_allclose(qpos[:, _qpos_adr(long_env, "drawer_bottom_joint")], [0, kitchen.DRAWER_TRAVEL, 0])
    np.testing.assert_allclose(qpos[:, _qpos_adr(long_env, "microwave_door_joint")], [0, 0, 1.55])
    microwave = xpos[:, _body(long_env, "microwave")]
    assert (np.abs(microwave[:2, :2]) > 2.0).any(axis=1).all() and np.abs(microwave[2, :2]).max() < 0.5
    door = xpos[:, _body(long_env, "microwave_door")]
    np.testing.assert_allclose(door[2] - microwave[2], [kitchen.MICROWAVE_HALF[0], -kitchen.MICROWAVE_HALF[1], 0],
                               atol=1e-6)


@pytest.mark.slow  # the initial-state program of the Goal suite
def test_joint_predicates_and_conjunctions_on_hand_built_states(goal_env, goal_start):
    """Goal task 0 (open the middle drawer), 7 (turn on the stove) and 3 (open the top drawer AND put the bowl in
    it) on a reset state whose joint positions are set by hand (the bowl stays on the table)."""
    data = jax.tree.map(lambda x: x[0], goal_start.data)
    travel = kitchen.DRAWER_TRAVEL

    def with_joint(joint, value):
        return data.replace(qpos=data.qpos.at[_qpos_adr(goal_env, joint)].set(value))

    assert not bool(goal_env.goal_reached(data, 0))
    assert bool(goal_env.goal_reached(with_joint("drawer_middle_joint", 0.7 * travel), 0))
    assert not bool(goal_env.goal_reached(with_joint("drawer_middle_joint", 0.5 * travel), 0))
    assert not bool(goal_env.goal_reached(with_joint("drawer_top_joint", travel), 0))  # the wrong drawer
    assert bool(goal_env.goal_reached(with_joint("stove_knob_joint", 0.8), 7))
    assert not bool(goal_env.goal_reached(with_joint("stove_knob_joint", 0.3), 7))
    top_open = with_joint("drawer_top_joint", travel)
    assert bool(goal_env.predicate(top_open, 3, 0)) and not bool(goal_env.predicate(top_open, 3, 1))
    assert not bool(goal_env.goal_reached(top_open, 3))  # a conjunction: the bowl is not in the drawer


@pytest.mark.slow  # the initial-state program of the Goal suite
def test_a_drawer_slides_only_along_its_joint_in_mujoco_c(goal_env, goal_start):
    """From a reset state, 20 N on the middle drawer: along +x it opens to its limit (damping 20 N·s/m: ~1 m/s);
    along y it stays put (placement damping 1e6 N·s/m: 2e-5 m/s, so under 0.1 mm in 2 s)."""
    model = goal_env.mj_model
    drawer = _body(goal_env, "drawer_middle")
    travel_adr = _qpos_adr(goal_env, "drawer_middle_joint")
    x_adr, y_adr = (_qpos_adr(goal_env, j) for j in placement_joints("drawer_middle"))
    for force, expected_travel in ((np.array([20.0, 0, 0]), kitchen.DRAWER_TRAVEL), (np.array([0, 20.0, 0]), 0.0)):
        data = mujoco.MjData(model)
        data.qpos[:] = np.asarray(goal_start.data.qpos[0])
        data.mocap_pos[:] = np.asarray(goal_start.data.mocap_pos[0])
        data.mocap_quat[:] = np.asarray(goal_start.data.mocap_quat[0])
        placed = data.qpos[[x_adr, y_adr]].copy()
        data.xfrc_applied[drawer, :3] = force
        for _ in range(int(2.0 / model.opt.timestep)):
            mujoco.mj_step(model, data)
        assert data.qpos[travel_adr] == pytest.approx(expected_travel, abs=5e-3)
        np.testing.assert_allclose(data.qpos[[x_adr, y_adr]], placed, atol=1e-4)


# ----------------------------------------------------------------------------------------------- experts
@pytest.mark.slow
@pytest.mark.parametrize("suite, tasks", [("goal", GOAL_TASKS), ("long", LONG_TASKS)])
def test_expert_succeeds_on_representative_tasks(suite, tasks, request):
    """The experts open drawers (hooking the handle), push the plate, turn the knob, place objects in drawers and
    the microwave and close them, within the suite's step limit."""
    env = request.getfixturevalue(f"{suite}_env")
    start = request.getfixturevalue(f"{suite}_start")
    result = rollout(env, experts.expert_policy(env), start, env.max_steps, jax.random.PRNGKey(0))
    assert np.asarray(result.success).all(), dict(zip(tasks, np.asarray(result.success)))
    assert (np.asarray(result.length) < env.max_steps).all()
