"""The expert's primitives and its sequencing on hand-placed states (no simulation): the targets, the phase each
primitive moves to and the direction of the commanded action, computed by hand from the suite constants.

A hand-placed state sets only what the primitives read (body poses and joint positions); every other body sits
at the origin. The suites' tables are real (`envs.tables`): the tests name bodies through them.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import experts, primitives, scene
from envs.core import State
from envs.primitives import PickPlacePhase as PP
from envs.primitives import PushPhase
from envs.suites import kitchen
from envs.suites.base import ACTUATE, CLOSE, IN, NO_GOAL, OPEN, PICK_PLACE, PUSH, TURN_ON

SPATIAL_TASK = 0  # the bowl_target (a rim grasp) on the plate
GOAL_OPEN_DRAWER, GOAL_OPEN_AND_PLACE, GOAL_PUSH_PLATE, GOAL_TURN_ON = 0, 3, 5, 7
LONG_MICROWAVE = 6  # the mug into the microwave (entered from the front), then close its door
LONG_DRAWER = 3  # the bowl into the bottom drawer, then close it


class _Data(NamedTuple):
    """The fields of ``mjx.Data`` the primitives read."""

    xpos: jax.Array
    xmat: jax.Array
    xquat: jax.Array
    qpos: jax.Array


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _state(env, task: int, hand=(0.05, 0.0, 0.32), finger_angle=0.0, bodies=(), qpos=()) -> State:
    """The gripper pointing down at ``hand`` with its finger axis (local y) at world angle ``finger_angle``;
    ``bodies``: (body id, position, yaw) each; ``qpos``: (address, value) each."""
    nbody = env.mj_model.nbody
    xpos, xmat = np.zeros((nbody, 3)), np.tile(np.eye(3), (nbody, 1, 1))
    xquat = np.tile([1.0, 0.0, 0.0, 0.0], (nbody, 1))
    gripper = env.tables.hand.body
    # Pointing down with the finger axis at φ: R_z(φ + π/2) R_x(π), quaternion (0, cos(θ/2), sin(θ/2), 0).
    theta = finger_angle + np.pi / 2
    xpos[gripper] = hand
    xmat[gripper] = _yaw_matrix(theta) @ np.diag([1.0, -1.0, -1.0])
    xquat[gripper] = [0.0, np.cos(theta / 2), np.sin(theta / 2), 0.0]
    for body, position, yaw in bodies:
        xpos[body], xmat[body] = position, _yaw_matrix(yaw)
    qpos_values = np.zeros(env.mj_model.nq)
    for address, value in qpos:
        qpos_values[address] = value
    data = _Data(*(jnp.asarray(a, jnp.float32) for a in (xpos, xmat, xquat, qpos_values)))
    return State(data, {}, jnp.zeros(()), jnp.zeros((), bool), {"task_id": jnp.asarray(task, jnp.int32)})


def _carry(phase: int, stage: int = 0, timer: int = 0, jitter: int = 0) -> primitives.ExpertCarry:
    return primitives.ExpertCarry(*(jnp.asarray(v, jnp.int32) for v in (stage, phase, timer, jitter)))


_pick_and_place = jax.jit(primitives.pick_and_place)
_push = jax.jit(primitives.push)
_actuate = jax.jit(primitives.actuate)
_action = jax.jit(experts.command_action, static_argnums=3)
_primitive_command = jax.jit(experts.primitive_command, static_argnums=1)


def _goal_body(env, task: int, goal: int = 0, field: str = "subject_body") -> int:
    return int(getattr(env.tables.goals, field)[task, goal])


# ----------------------------------------------------------------------------------------------- tables
def test_tables_hold_every_tasks_goals_as_arrays(goal_env, long_env):
    goals = goal_env.tables.goals
    assert goals.kind.shape == (10, 2) and goals.place_offset.shape == (10, 2, 3)
    assert goals.kind[GOAL_OPEN_AND_PLACE].tolist() == [OPEN, IN]
    assert goals.primitive[GOAL_OPEN_AND_PLACE].tolist() == [ACTUATE, PICK_PLACE]
    assert goals.primitive[GOAL_PUSH_PLATE, 0] == PUSH and goals.kind[GOAL_PUSH_PLATE, 1] == NO_GOAL
    np.testing.assert_array_equal(goal_env.tables.goal_count, [1, 1, 1, 2, 1, 1, 1, 1, 1, 1])
    assert long_env.tables.goals.has_entry[LONG_MICROWAVE].tolist() == [True, False]
    assert long_env.tables.goals.kind[LONG_MICROWAVE, 1] == CLOSE
    joints = goal_env.tables.joints
    assert joints.opening.point.shape == (goal_env.tables.num_joints, 3)
    assert experts.used_primitives(goal_env.tables) == (PICK_PLACE, PUSH, ACTUATE)


def test_tables_are_a_pytree_read_inside_jit(goal_env, spatial):
    """The tables pass through jit as data; a row gathered with traced indices matches NumPy indexing."""
    tables = goal_env.tables
    row = jax.jit(lambda t, task, goal: t.goals.at(task, goal))(tables, jnp.int32(GOAL_OPEN_AND_PLACE), 1)
    assert int(row.kind) == IN and int(row.subject_body) == tables.goals.subject_body[3, 1]
    assert experts.used_primitives(spatial.tables) == (PICK_PLACE,)
    assert spatial.tables.num_joints == 0 and len(jax.tree.leaves(spatial.tables)) > 20


# ----------------------------------------------------------------------------------------------- pick and place
_BOWL = (0.10, -0.05, 0.001)


def _bowl_state(spatial, hand, finger_angle=0.0, bowl=_BOWL, yaw=0.0):
    return _state(spatial, SPATIAL_TASK, hand, finger_angle, [(_goal_body(spatial, SPATIAL_TASK), bowl, yaw)])


def test_pick_and_place_approaches_above_the_rim_wall_nearest_plus_y(spatial):
    """A rim grasp of a bowl at yaw 0 (8 wall segments) is at the wall at +y: (x, y + 0.052), finger axis at π/2,
    hover height max(0.30, grasp height 0.039 + 0.10). From the home pose the hand moves a full step in +x, a
    little in +y and down: ((0.10 - 0.05) / 0.05, 0.002 / 0.05, (0.30 - 0.32) / 0.05), fingers open."""
    state = _bowl_state(spatial, hand=(0.05, 0.0, 0.32), finger_angle=np.pi / 2)
    command = _pick_and_place(spatial.tables, _carry(PP.APPROACH), state)
    np.testing.assert_allclose(command.target, [0.10, -0.05 + scene.BOWL_RIM_RADIUS, 0.30], atol=1e-6)
    assert float(command.finger_angle) == pytest.approx(np.pi / 2, abs=1e-6)
    assert int(command.next_phase) == PP.APPROACH and bool(command.align) and not bool(command.grip)
    assert float(command.speed_limit) == primitives.FULL_SPEED and not bool(command.finished)
    action = _action(command, primitives.hand_pose(spatial.tables, state), jax.random.PRNGKey(0), 0.0)
    np.testing.assert_allclose(action, [1.0, 0.04, -0.4, 0.0, 0.0, 0.0, -1.0], atol=1e-5)


def test_a_turned_bowl_is_grasped_at_the_wall_its_symmetry_brings_nearest_plus_y(spatial):
    """Yaw 0.3: round((π/2 − 0.3) / (π/4)) = 2 segments, so the wall at angle 0.3 + π/2."""
    state = _bowl_state(spatial, hand=(0.05, 0.0, 0.32), yaw=0.3)
    command = _pick_and_place(spatial.tables, _carry(PP.APPROACH), state)
    angle = 0.3 + np.pi / 2
    expected_xy = np.array(_BOWL[:2]) + scene.BOWL_RIM_RADIUS * np.array([np.cos(angle), np.sin(angle)])
    np.testing.assert_allclose(command.target[:2], expected_xy, atol=1e-6)
    assert float(command.finger_angle) == pytest.approx(angle, abs=1e-5)


@pytest.mark.parametrize("finger_angle, expected", [
    (np.pi / 2, PP.DESCEND),  # above the grasp and aligned
    (-np.pi / 2, PP.DESCEND),  # a half turn away: the same grasp for a parallel gripper
    (np.pi / 2 + 0.1, PP.APPROACH),  # 0.1 rad off (tolerance 0.05)
])
def test_pick_and_place_descends_once_above_the_grasp_and_aligned(spatial, finger_angle, expected):
    hover = (_BOWL[0], _BOWL[1] + scene.BOWL_RIM_RADIUS, 0.30)
    command = _pick_and_place(spatial.tables, _carry(PP.APPROACH), _bowl_state(spatial, hover, finger_angle))
    assert int(command.next_phase) == expected


@pytest.mark.parametrize("timer, jitter, expected", [(4, 0, PP.CLOSE_FINGERS), (5, 0, PP.LIFT),
                                                     (6, 2, PP.CLOSE_FINGERS), (7, 2, PP.LIFT)])
def test_closing_waits_close_steps_plus_the_jitter(spatial, timer, jitter, expected):
    grasp = (_BOWL[0], _BOWL[1] + scene.BOWL_RIM_RADIUS, _BOWL[2] + 0.038)
    command = _pick_and_place(spatial.tables, _carry(PP.CLOSE_FINGERS, timer=timer, jitter=jitter),
                              _bowl_state(spatial, grasp, np.pi / 2))
    assert int(command.next_phase) == expected and bool(command.grip) and not bool(command.align)


def test_a_dropped_object_sends_pick_and_place_back_to_approach(spatial):
    """Carrying, but the bowl is on the table 0.3 m below the hand: lost."""
    command = _pick_and_place(spatial.tables, _carry(PP.CARRY, timer=10),
                              _bowl_state(spatial, hand=(0.10, 0.002, 0.34), finger_angle=np.pi / 2))
    assert int(command.next_phase) == PP.APPROACH


def test_carrying_without_an_entry_goes_to_lower_over_the_plate(spatial):
    """A held bowl right above the plate (Spatial has no entry points): CARRY skips ENTER and INSERT. The
    carry height puts the bowl's bottom (its origin) at 0.29 m."""
    plate = _goal_body(spatial, SPATIAL_TASK, field="target_body")
    bowl = (0.2, 0.1, 0.25)
    hand = (bowl[0], bowl[1] + scene.BOWL_RIM_RADIUS, bowl[2] + 0.038)
    state = _state(spatial, SPATIAL_TASK, hand, np.pi / 2, [(_goal_body(spatial, SPATIAL_TASK), bowl, 0.0),
                                                            (plate, (0.2, 0.1, 0.0), 0.0)])
    command = _pick_and_place(spatial.tables, _carry(PP.CARRY, timer=primitives.SETTLE_STEPS), state)
    assert int(command.next_phase) == PP.LOWER and bool(command.grip)
    np.testing.assert_allclose(command.target, [hand[0], hand[1], hand[2] + 0.29 - bowl[2]], atol=1e-6)
    assert float(command.speed_limit) == pytest.approx(primitives.CARRY_SPEED)


@pytest.mark.parametrize("suite, task, expected", [("spatial", SPATIAL_TASK, PP.RETREAT),
                                                   ("long", LONG_MICROWAVE, PP.WITHDRAW)])
def test_release_withdraws_only_from_a_container_entered_from_the_front(suite, task, expected, request):
    env = request.getfixturevalue("spatial" if suite == "spatial" else "long_env")
    carry = _carry(PP.RELEASE, timer=primitives.RELEASE_STEPS)
    command = _pick_and_place(env.tables, carry, _state(env, task, hand=(0.3, 0.0, 0.2)))
    assert int(command.next_phase) == expected and not bool(command.grip)


def test_pick_and_place_finishes_back_at_hover_height(spatial):
    hover = (_BOWL[0], _BOWL[1] + scene.BOWL_RIM_RADIUS, 0.30)
    finished = _pick_and_place(spatial.tables, _carry(PP.RETREAT), _bowl_state(spatial, hover)).finished
    still_low = _pick_and_place(spatial.tables, _carry(PP.RETREAT), _bowl_state(spatial, (*hover[:2], 0.2))).finished
    assert bool(finished) and not bool(still_low)


# ----------------------------------------------------------------------------------------------- push
def _plate_state(goal_env, hand, plate=(0.0, 0.0, 0.008)):
    """Goal task 5: the plate at ``plate`` and the stove placed so that the centre of its front region, at
    (0.22, −0.01) in the stove frame, is 0.2 m in +x of the origin."""
    stove = _goal_body(goal_env, GOAL_PUSH_PLATE, field="target_body")
    return _state(goal_env, GOAL_PUSH_PLATE, hand, 0.0,
                  [(_goal_body(goal_env, GOAL_PUSH_PLATE), plate, 0.0), (stove, (0.2 - 0.22, 0.01, 0.0), 0.0)])


def test_push_starts_behind_the_object_and_pushes_toward_the_region(goal_env):
    behind = -(float(goal_env.tables.objects.push_half_width[1]) + primitives.PUSH_CLEARANCE)
    approach = _push(goal_env.tables, _carry(PushPhase.APPROACH), _plate_state(goal_env, (0.05, 0.0, 0.32)))
    np.testing.assert_allclose(approach.target, [behind, 0.0, primitives.HOVER_HEIGHT], atol=1e-6)
    assert float(approach.finger_angle) == pytest.approx(np.pi / 2) and bool(approach.grip)
    contact = (behind, 0.0, primitives.PUSH_HEIGHT)
    pushing = _push(goal_env.tables, _carry(PushPhase.PUSHING), _plate_state(goal_env, contact))
    np.testing.assert_allclose(pushing.target, [behind + primitives.PUSH_LEAD, 0.0, primitives.PUSH_HEIGHT],
                               atol=1e-6)
    assert int(pushing.next_phase) == PushPhase.PUSHING
    # 0.04 m ahead is 0.8 of a full step, capped at the push speed, straight along +x.
    action = _action(pushing, primitives.hand_pose(goal_env.tables, _plate_state(goal_env, contact)),
                     jax.random.PRNGKey(0), 0.0)
    np.testing.assert_allclose(action[:3], [primitives.PUSH_SPEED, 0.0, 0.0], atol=1e-6)


def test_push_backs_off_once_the_object_is_there_and_restarts_if_the_fingers_slip(goal_env):
    at_goal = (0.2 - 0.005, 0.0, 0.008)
    done = _push(goal_env.tables, _carry(PushPhase.PUSHING), _plate_state(goal_env, (0.1, 0.0, 0.03), at_goal))
    assert int(done.next_phase) == PushPhase.BACK_OFF
    slipped = _push(goal_env.tables, _carry(PushPhase.PUSHING), _plate_state(goal_env, (0.0, 0.2, 0.03)))
    assert int(slipped.next_phase) == PushPhase.APPROACH


# ----------------------------------------------------------------------------------------------- actuate
def test_opening_a_drawer_pulls_its_handle_toward_the_agent(goal_env):
    """The middle drawer at the origin: the fingers hook behind the handle and pull along +x until the drawer is
    past 92 % of its travel, then back off."""
    tables = goal_env.tables
    joint = int(tables.goals.subject[GOAL_OPEN_DRAWER, 0])
    drawer, adr = int(tables.joints.body[joint]), int(tables.joints.qpos_adr[joint])
    contact = tables.joints.opening.point[joint]
    at_handle = _state(goal_env, GOAL_OPEN_DRAWER, contact, np.pi / 2, [(drawer, (0.0, 0.0, 0.0), 0.0)])
    command = _actuate(tables, _carry(PushPhase.PUSHING), at_handle)
    np.testing.assert_allclose(command.target, contact + [primitives.PUSH_LEAD, 0, 0], atol=1e-6)
    assert int(command.next_phase) == PushPhase.PUSHING and bool(command.grip)
    action = _action(command, primitives.hand_pose(tables, at_handle), jax.random.PRNGKey(0), 0.0)
    np.testing.assert_allclose(action, [primitives.PUSH_SPEED, 0, 0, 0, 0, 0, 1.0], atol=1e-5)
    opened = _state(goal_env, GOAL_OPEN_DRAWER, contact, np.pi / 2, [(drawer, (0.0, 0.0, 0.0), 0.0)],
                    [(adr, 0.95 * kitchen.DRAWER_TRAVEL)])
    assert int(_actuate(tables, _carry(PushPhase.PUSHING), opened).next_phase) == PushPhase.BACK_OFF


def test_turning_on_the_knob_pushes_its_lever_in_the_knobs_frame(goal_env):
    """TurnOn pushes the lever along the knob's +y; with the knob turned a quarter turn that is world −x."""
    tables = goal_env.tables
    assert tables.goals.kind[GOAL_TURN_ON, 0] == TURN_ON
    joint = int(tables.goals.subject[GOAL_TURN_ON, 0])
    knob = int(tables.joints.body[joint])
    state = _state(goal_env, GOAL_TURN_ON, (0.0, 0.0, 0.5), 0.0, [(knob, (0.3, 0.1, 0.0), np.pi / 2)])
    command = _actuate(tables, _carry(PushPhase.APPROACH), state)
    point = tables.joints.opening.point[joint]
    contact = np.array([0.3 - point[1], 0.1 + point[0], point[2]])  # R_z(π/2) (x, y, z) = (−y, x, z)
    np.testing.assert_allclose(command.target, [contact[0], contact[1], primitives.HOVER_HEIGHT], atol=1e-6)
    # The palm's long side across the push: the finger axis at the push angle (π) + π/2 (modulo a half turn).
    assert float(primitives.wrap_half_turn(command.finger_angle - 1.5 * np.pi)) == pytest.approx(0.0, abs=1e-5)
    at_lever = _state(goal_env, GOAL_TURN_ON, contact, 0.0, [(knob, (0.3, 0.1, 0.0), np.pi / 2)])
    pushing = _actuate(tables, _carry(PushPhase.PUSHING), at_lever)
    np.testing.assert_allclose(pushing.target, contact + [-primitives.PUSH_LEAD, 0.0, 0.0], atol=1e-6)


def test_closing_a_drawer_pushes_it_and_backs_off_clear_of_the_handle(long_env):
    """Long task 3's second goal closes the bottom drawer: push along −x, back off 5 cm toward the agent."""
    tables = long_env.tables
    assert tables.goals.kind[LONG_DRAWER, 1] == CLOSE
    joint = int(tables.goals.subject[LONG_DRAWER, 1])
    drawer = int(tables.joints.body[joint])
    contact = tables.joints.closing.point[joint]
    state = _state(long_env, LONG_DRAWER, contact, np.pi / 2, [(drawer, (0.0, 0.0, 0.0), 0.0)])
    command = _actuate(tables, _carry(PushPhase.BACK_OFF, stage=1), state)
    np.testing.assert_allclose(command.target, contact + [0.05, 0.0, 0.0], atol=1e-6)
    pushing = _actuate(tables, _carry(PushPhase.PUSHING, stage=1), state)
    np.testing.assert_allclose(pushing.target, contact + [-primitives.PUSH_LEAD, 0.0, 0.0], atol=1e-6)


# ----------------------------------------------------------------------------------------------- sequencing
def _command(finished: bool, next_phase: int) -> primitives.Command:
    zero = jnp.zeros(())
    return primitives.Command(jnp.zeros(3), zero, jnp.array(False), jnp.array(False), zero,
                              jnp.asarray(next_phase, jnp.int32), jnp.asarray(finished))


@pytest.mark.parametrize("task, carry, command, expected", [
    # A two-goal task (open the top drawer, then the bowl in it): finishing goal 0 starts goal 1 at phase 0.
    (GOAL_OPEN_AND_PLACE, (0, PushPhase.RETREAT, 7), (True, PushPhase.RETREAT), (1, 0, 0)),
    # Finishing the last goal holds its final phase; the timer keeps counting.
    (GOAL_OPEN_AND_PLACE, (1, PP.RETREAT, 7), (True, PP.RETREAT), (1, PP.RETREAT, 8)),
    (GOAL_OPEN_DRAWER, (0, PushPhase.RETREAT, 3), (True, PushPhase.RETREAT), (0, PushPhase.RETREAT, 4)),
    # A new phase restarts the timer.
    (GOAL_OPEN_DRAWER, (0, PushPhase.DESCEND, 30), (False, PushPhase.PUSHING), (0, PushPhase.PUSHING, 0)),
])
def test_the_expert_runs_a_tasks_goals_in_order(goal_env, task, carry, command, expected):
    stage, phase, timer = carry
    state = _state(goal_env, task)
    result = experts.next_carry(goal_env.tables, _carry(phase, stage, timer), state, _command(*command),
                                jax.random.PRNGKey(0), 0)
    assert (int(result.stage), int(result.phase), int(result.timer)) == expected
    assert int(result.jitter) == 0


def test_the_expert_uses_the_current_goals_primitive(goal_env):
    """Goal task 3 at stage 0 (open the drawer) commands the actuate stroke, at stage 1 the pick-and-place."""
    tables = goal_env.tables
    state = _state(goal_env, GOAL_OPEN_AND_PLACE)
    used = experts.used_primitives(tables)
    for stage, primitive in ((0, primitives.actuate), (1, primitives.pick_and_place)):
        carry = _carry(0, stage)
        selected = _primitive_command(tables, used, carry, state)
        np.testing.assert_array_equal(selected.target, jax.jit(primitive)(tables, carry, state).target)
