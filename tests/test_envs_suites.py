"""The environments end to end: API, determinism, physics stability, NaN isolation, MJX vs MuJoCo C, the ray
caster vs MuJoCo C's ``mj_ray``, contact extraction vs MuJoCo C, and the experts' success.

Compiling an MJX program costs tens of seconds on a small CPU, so every test here reuses a handful of compiled
functions (module fixtures) with the same batch shapes: NUM_ENVS environments, HORIZON control steps.
"""

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import camera, experts, predicates, robot
from envs.evaluate import evaluate_suite, initial_state_batch
from envs.rollout import rollout

# Every test here steps or resets a compiled MJX program (tens of seconds to compile on a small CPU).
pytestmark = pytest.mark.slow

NUM_ENVS = 2
HORIZON = 40
IMAGE_SIZE = 16


@pytest.fixture(scope="module")
def spatial():
    return envs.make("spatial", image_size=IMAGE_SIZE)


@pytest.fixture(scope="module")
def object_env():
    return envs.make("object", image_size=IMAGE_SIZE)


@pytest.fixture(scope="module")
def run_actions(spatial):
    """jit: (states (N,), actions (T, N, 7)) -> (final states, per-step qpos (T, N, nq), per-step info)."""

    def run(states, actions):
        def body(state, action):
            state = jax.vmap(spatial.step)(state, action)
            return state, (state.data.qpos, state.info)

        return jax.lax.scan(body, states, actions)

    return jax.jit(run)


@pytest.fixture(scope="module")
def start(spatial):
    return spatial.initial_states(task_id=4, num=NUM_ENVS)


def _random_actions(seed, scale=1.0):
    return jnp.asarray(np.random.default_rng(seed).uniform(-scale, scale, (HORIZON, NUM_ENVS, 7)), jnp.float32)


# ----------------------------------------------------------------------------------------------- API
def test_registry_and_shapes(spatial, start):
    assert set(envs.SUITES) >= {"spatial", "object"}
    for suite in ("spatial", "object"):
        instructions = envs.suite_instructions(suite)
        assert len(instructions) == 10 and len(set(instructions)) == 10
    assert spatial.instructions == envs.suite_instructions("spatial")
    assert spatial.max_steps == 220 and isinstance(spatial.mj_model, mujoco.MjModel)
    assert start.obs["image"].shape == (NUM_ENVS, IMAGE_SIZE, IMAGE_SIZE, 3) and start.obs["image"].dtype == jnp.uint8
    assert start.obs["wrist_image"].shape == (NUM_ENVS, IMAGE_SIZE, IMAGE_SIZE, 3)
    assert start.obs["state"].shape == (NUM_ENVS, 8) and start.obs["state"].dtype == jnp.float32
    assert set(start.info) >= {"success", "step", "task_id", "invalid_action"}
    np.testing.assert_array_equal(start.info["task_id"], [4, 4])
    assert not bool(jnp.any(start.done))
    with pytest.raises(ValueError):
        envs.make("no_such_suite")


def test_proprioception_reads_the_gripper_pose(spatial, start):
    """Home pose, pointing down (axis-angle of a half turn about x), fingers open (+0.04, −0.04)."""
    np.testing.assert_allclose(start.obs["state"][0], [*robot.HOME_POSITION, np.pi, 0, 0, 0.04, -0.04], atol=1e-5)


def test_images_show_the_scene(start):
    """Not blank: many distinct colours, and the agent view differs from the wrist view."""
    image, wrist = np.asarray(start.obs["image"][0]), np.asarray(start.obs["wrist_image"][0])
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 8
    assert np.abs(image.astype(int) - wrist.astype(int)).mean() > 5


# ----------------------------------------------------------------------------------------------- determinism
def test_initial_states_are_deterministic_and_seeded(spatial, start):
    again = spatial.initial_states(task_id=4, num=NUM_ENVS)
    fresh = spatial.initial_states(task_id=4, num=NUM_ENVS, seed=7)
    np.testing.assert_array_equal(again.data.qpos, start.data.qpos)
    np.testing.assert_array_equal(again.obs["image"], start.obs["image"])
    assert not np.allclose(fresh.data.qpos, start.data.qpos)
    assert not np.allclose(start.data.qpos[0], start.data.qpos[1])  # the trials differ from each other


def test_stepping_is_deterministic(run_actions, start):
    actions = _random_actions(0)
    first, second = run_actions(start, actions)[1][0], run_actions(start, actions)[1][0]
    np.testing.assert_array_equal(first, second)


# ----------------------------------------------------------------------------------------------- physics
def test_random_actions_stay_stable(spatial, run_actions, start):
    """Three chained random-action segments (120 control steps, 1200 physics steps): finite, bounded, no
    divergence flag, objects still on or above the table."""
    state = start
    for seed in range(3):
        state, (qpos, info) = run_actions(state, _random_actions(seed))
        assert np.isfinite(np.asarray(qpos)).all()
        assert not np.asarray(info["physics_error"]).any()
    bowls = np.asarray(state.data.xpos)[:, spatial.tables.objects.body]
    assert (bowls[..., 2] > -0.01).all() and (np.abs(bowls[..., :2]) < 1.0).all()


def test_nan_action_is_a_flagged_no_op_that_leaves_the_batch_alone(run_actions, start):
    actions = _random_actions(1)
    poisoned = actions.at[5:10, 0, 2].set(jnp.nan).at[12, 0, 6].set(jnp.inf)
    _, (qpos_clean, _) = run_actions(start, actions)
    _, (qpos_poisoned, info) = run_actions(start, poisoned)
    invalid = np.asarray(info["invalid_action"])
    assert invalid[5:10, 0].all() and invalid[12, 0] and invalid.sum() == 6
    assert np.isfinite(np.asarray(qpos_poisoned)).all()
    np.testing.assert_array_equal(qpos_poisoned[:, 1], qpos_clean[:, 1])  # the other environment is untouched
    np.testing.assert_array_equal(qpos_poisoned[:5, 0], qpos_clean[:5, 0])  # identical until the first NaN


def test_one_control_step_matches_mujoco_c(spatial, run_actions, start):
    """The MJX control step (action -> mocap target + finger target, 10 physics steps) against MuJoCo C stepping
    the same model from the same state with the action applied by hand (LIBERO scaling)."""
    actions = _random_actions(2, scale=0.8)
    _, (qpos, _) = run_actions(start, actions)
    model, data = spatial.mj_model, mujoco.MjData(spatial.mj_model)
    data.qpos[:] = np.asarray(start.data.qpos[0])
    data.mocap_pos[:] = np.asarray(start.data.mocap_pos[0])
    data.mocap_quat[:] = np.asarray(start.data.mocap_quat[0])
    mujoco.mj_forward(model, data)
    action = np.asarray(actions[0, 0], np.float64)
    gripper = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "gripper")
    target = model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "gripper_target")]
    delta, target_quat = np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(delta, action[3:6] / np.linalg.norm(action[3:6]), 0.5 * np.linalg.norm(action[3:6]))
    mujoco.mju_mulQuat(target_quat, delta, data.xquat[gripper])
    data.mocap_pos[target] = data.xpos[gripper] + 0.05 * action[:3]
    data.mocap_quat[target] = target_quat
    opening = (1 - action[6]) / 2 * robot.FINGER_OPEN + (1 + action[6]) / 2 * robot.FINGER_CLOSED_TARGET
    data.ctrl[:] = opening
    for _ in range(10):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(np.asarray(qpos[0, 0]), data.qpos, atol=2e-3)


# ----------------------------------------------------------------------------------------------- sensing
def _c_data(env, state, index=0):
    data = mujoco.MjData(env.mj_model)
    data.qpos[:] = np.asarray(state.data.qpos[index])
    data.mocap_pos[:] = np.asarray(state.data.mocap_pos[index])
    data.mocap_quat[:] = np.asarray(state.data.mocap_quat[index])
    mujoco.mj_forward(env.mj_model, data)
    return data


def test_ray_caster_matches_mujoco_mj_ray(spatial, start):
    single = jax.tree.map(lambda x: x[0], start.data)
    data = _c_data(spatial, start)
    cam = camera.Camera.from_model(spatial.mj_model, "agentview", 24, 24)
    origin, directions = camera.camera_rays(cam, single)
    distance, geom_id, _ = camera.cast_rays(spatial.scene_geoms, origin, directions, single)
    distance, geom_id, directions = np.asarray(distance), np.asarray(geom_id), np.asarray(directions, np.float64)
    groups = np.array([1, 1, 1, 0, 0, 0], np.uint8)
    expected_distance, expected_id = np.zeros(len(directions)), np.zeros(len(directions), np.int32)
    for k, direction in enumerate(directions):
        hit = np.array([-1], np.int32)
        expected_distance[k] = mujoco.mj_ray(spatial.mj_model, data, np.asarray(origin, np.float64), direction,
                                             groups, 1, -1, hit)
        expected_id[k] = hit[0]
    assert (expected_id >= 0).mean() > 0.5  # the test looks at the scene, not at the sky
    assert (geom_id == expected_id).mean() > 0.98  # a few silhouette pixels may round the other way
    agree = (geom_id == expected_id) & (expected_id >= 0)
    np.testing.assert_allclose(distance[agree], expected_distance[agree], rtol=1e-4, atol=1e-4)


def test_contact_extraction_matches_mujoco_c(spatial, run_actions, start):
    """After settling, which bowl touches which fixture, per MJX's contact list and per MuJoCo C's."""
    settled, _ = run_actions(start, jnp.zeros((HORIZON, NUM_ENVS, 7)).at[..., 6].set(-1.0))
    model = spatial.mj_model
    data = _c_data(spatial, settled)
    body = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    touching_c = {frozenset((model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]))
                  for c in data.contact[:data.ncon] if c.dist < predicates.TOUCH_DISTANCE}
    single = jax.tree.map(lambda x: x[0], settled.data)
    checked = 0
    for bowl in ("bowl_target", "bowl_other"):
        for fixture in ("plate", "ramekin", "cookie_box", "stove", "cabinet"):
            expected = frozenset((body(bowl), body(fixture))) in touching_c
            actual = bool(predicates.bodies_in_contact(single, spatial.tables.geom_body, body(bowl), body(fixture)))
            assert actual is expected, (bowl, fixture)
            checked += expected
    assert checked >= 2  # task 4: the target bowl in the cabinet's drawer, the other one on the ramekin


# ----------------------------------------------------------------------------------------------- experts
def _assert_expert_success(success, num_tasks):
    per_task = np.asarray(success).reshape(num_tasks, -1)
    assert per_task.mean() >= 0.95, per_task.mean(axis=1)
    assert per_task.mean(axis=1).min() >= 0.5, per_task.mean(axis=1)


def test_spatial_expert_succeeds_in_an_evaluation_report(spatial, capsys):
    report = evaluate_suite(spatial, experts.expert_policy(spatial), trials=NUM_ENVS, tasks_per_batch=5,
                            physics="mjx")
    # Progress before the first batch, then after each batch of five tasks: the episodes done and their successes.
    lines = capsys.readouterr().err.splitlines()
    first = sum(task["successes"] for task in report["tasks"][:5])
    total = sum(task["successes"] for task in report["tasks"])
    assert [line.rsplit(",", 1)[0] for line in lines] == [
        f"spatial: 0/{10 * NUM_ENVS} episodes",
        f"spatial: {5 * NUM_ENVS}/{10 * NUM_ENVS} episodes, {first} succeeded",
        f"spatial: {10 * NUM_ENVS}/{10 * NUM_ENVS} episodes, {total} succeeded"]
    json.dumps(report)  # JSON-able as eval.py writes it
    assert [task["instruction"] for task in report["tasks"]] == spatial.instructions
    assert all(task["trials"] == NUM_ENVS for task in report["tasks"])
    _assert_expert_success([[task["success_rate"]] for task in report["tasks"]], spatial.num_tasks)
    assert report["success_rate"] == pytest.approx(np.mean([task["success_rate"] for task in report["tasks"]]))


def test_object_expert_succeeds_and_recording_freezes_finished_episodes(object_env):
    steps = 100  # the expert needs about 80; unfinished episodes count as failures
    result = rollout(object_env, experts.expert_policy(object_env), initial_state_batch(object_env, 1),
                     steps, jax.random.PRNGKey(0), record=True)
    _assert_expert_success(result.success, object_env.num_tasks)
    trajectory, length = result.trajectory, np.asarray(result.length)
    num_envs = object_env.num_tasks
    assert trajectory["image"].shape == (num_envs, steps, IMAGE_SIZE, IMAGE_SIZE, 3)
    assert trajectory["action"].shape == (num_envs, steps, 7) and trajectory["state"].shape == (num_envs, steps, 8)
    active, proprio = np.asarray(trajectory["active"]), np.asarray(trajectory["state"])
    np.testing.assert_array_equal(active.sum(axis=1), length)
    for env_index in np.flatnonzero(length < steps - 1):
        done_at = length[env_index]
        assert np.asarray(trajectory["done"])[env_index, done_at - 1]
        frozen = proprio[env_index, done_at:]
        np.testing.assert_array_equal(frozen, np.broadcast_to(frozen[0], frozen.shape))
