"""Physics stability: the cause of the random-action blow-ups, its fix in the scenes, and divergence
detection in `Env.step`.

The cause: MJX integrates the gyroscopic force ω × Iω explicitly, so a small free body with unequal principal
moments spinning about a non-principal axis gains energy every step. MuJoCo C (the reference here) integrates the
same model without gain. The scenes now give every free body an isotropic inertia (`envs.scene.isotropic_inertia`),
for which ω × Iω = 0. The long random-action runs are `bench/physics_stability.py`.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import robot, scene
from envs.core import MAX_SPEED, PHYSICS_DT
from envs.suites import SUITES

SPIN = 60.0  # rad/s: what a random swipe of the gripper gives a small box (bench/results/physics_stability_cpu.md)
SPIN_AXIS = np.array([0.1, 1.0, 0.1]) / np.linalg.norm([0.1, 1.0, 0.1])  # near the intermediate axis


def _suite_mjcf(name: str, isotropic: bool) -> tuple[str, str]:
    suite = SUITES[name]
    mocap, gripper, equality, actuators = robot.gripper_xml()
    free_bodies = "".join(o.xml for o in suite.objects)
    parts = (suite.name, suite.static_xml + "".join(f.xml for f in suite.fixtures), free_bodies, gripper, mocap,
             equality, actuators, PHYSICS_DT)
    return (scene.assemble(*parts) if isotropic else scene._mjcf(*parts)), free_bodies


def _free_bodies(model: mujoco.MjModel) -> list[int]:
    gripper = model.body("gripper").id
    return [b for b in range(model.nbody) if model.body_jntnum[b] and b != gripper
            and model.jnt_type[model.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE]


@pytest.mark.parametrize("suite", sorted(SUITES))
def test_free_bodies_get_isotropic_inertia_with_their_mass_and_centre_of_mass(suite):
    fixed = mujoco.MjModel.from_xml_string(_suite_mjcf(suite, isotropic=True)[0])
    original = mujoco.MjModel.from_xml_string(_suite_mjcf(suite, isotropic=False)[0])
    bodies = _free_bodies(fixed)
    assert bodies and bodies == _free_bodies(original)
    for b in bodies:
        if fixed.body(b).name == "plate":  # scene.KEEP_INERTIA
            np.testing.assert_array_equal(fixed.body_inertia[b], original.body_inertia[b])
            continue
        np.testing.assert_allclose(fixed.body_mass[b], original.body_mass[b], rtol=1e-6)
        np.testing.assert_allclose(fixed.body_ipos[b], original.body_ipos[b], atol=1e-8)
        np.testing.assert_allclose(fixed.body_inertia[b], np.mean(original.body_inertia[b]), rtol=1e-6)
    # Everything else (the gripper, fixtures, options) is untouched.
    np.testing.assert_array_equal(fixed.body_inertia[fixed.body("gripper").id],
                                  original.body_inertia[original.body("gripper").id])
    assert fixed.opt.timestep == original.opt.timestep and fixed.opt.integrator == original.opt.integrator


def _spinning_box(inertia, integrator: str) -> mujoco.MjModel:
    """One free body with the given principal moments, no contacts, no gravity, the scenes' step and integrator."""
    return mujoco.MjModel.from_xml_string(f"""
<mujoco><option timestep="{PHYSICS_DT}" integrator="{integrator}" gravity="0 0 0"/><worldbody><body>
  <freejoint/><inertial pos="0 0 0" mass="0.15" diaginertia="{' '.join(f'{v:.9g}' for v in inertia)}"/>
  <geom type="box" size="0.04 0.028 0.018" contype="0" conaffinity="0" mass="0"/>
</body></worldbody></mujoco>""")


def _spin_speeds(model: mujoco.MjModel, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(MJX, MuJoCo C) largest |ω| component after each of ``steps`` physics steps, from SPIN about SPIN_AXIS."""
    data = mujoco.MjData(model)
    data.qvel[3:] = SPIN * SPIN_AXIS
    c_speeds = []
    for _ in range(steps):
        mujoco.mj_step(model, data)
        c_speeds.append(np.abs(data.qvel[3:]).max())
    mjx_model = mjx.put_model(model)
    start = mjx.make_data(mjx_model)
    start = start.replace(qvel=start.qvel.at[3:].set(jnp.asarray(SPIN * SPIN_AXIS, start.qvel.dtype)))

    def physics_step(d, _):
        d = mjx.step(mjx_model, d)
        return d, jnp.abs(d.qvel[3:]).max()

    mjx_speeds = jax.jit(lambda d: jax.lax.scan(physics_step, d, None, length=steps)[1])(start)
    return np.asarray(mjx_speeds), np.asarray(c_speeds)


@pytest.mark.slow
def test_the_cause_mjx_pumps_energy_into_an_asymmetric_spinning_box_and_isotropic_inertia_removes_it():
    """The Long suite's cream cheese box (on the table of task 2, the issue's task) spun at 60 rad/s: with the
    inertia its geom gives, MJX's spin grows past MAX_SPEED while MuJoCo C's stays bounded; with the scene's
    isotropic inertia MJX keeps the spin, as MuJoCo C does."""
    original = mujoco.MjModel.from_xml_string(_suite_mjcf("long", isotropic=False)[0])
    fixed = mujoco.MjModel.from_xml_string(_suite_mjcf("long", isotropic=True)[0])
    integrator = mujoco.mjtIntegrator(original.opt.integrator).name.removeprefix("mjINT_").lower()
    assert integrator == "implicitfast"
    steps = 1000  # 5 s of free flight

    mjx_speed, c_speed = _spin_speeds(_spinning_box(original.body("cream_cheese").inertia, integrator), steps)
    assert c_speed.max() <= SPIN * 1.01  # the reference: no energy gain
    assert not np.all(np.isfinite(mjx_speed)) or mjx_speed.max() > MAX_SPEED  # MJX diverges

    mjx_speed, c_speed = _spin_speeds(_spinning_box(fixed.body("cream_cheese").inertia, integrator), steps)
    expected = np.abs(SPIN * SPIN_AXIS).max()  # isotropic: ω is constant
    np.testing.assert_allclose(c_speed, expected, rtol=1e-4)
    np.testing.assert_allclose(mjx_speed, c_speed, rtol=1e-3)


@pytest.fixture(scope="module")
def spatial():
    return envs.make("spatial", render=False)


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_a_velocity_over_the_bound_ends_the_episode_on_the_last_good_state(spatial):
    """Three envs: an ordinary one, one whose free object moves at 2·MAX_SPEED (a runaway, still finite), one with
    a NaN velocity. The last two are flagged (physics_error, done, max_speed reported) and keep their pre-step
    state; the first is untouched by its batch mates."""
    start = jax.jit(jax.vmap(spatial.reset))(jax.random.split(jax.random.PRNGKey(0), 3), jnp.zeros(3, jnp.int32))
    dof = int(spatial.mj_model.jnt_dofadr[spatial.mj_model.body_jntadr[spatial.tables.objects.body[0]]])
    qvel = start.data.qvel.at[1, dof + 2].set(2 * MAX_SPEED).at[2, dof + 2].set(jnp.nan)
    start = start.replace(data=start.data.replace(qvel=qvel))
    after = jax.jit(jax.vmap(spatial.step))(start, jnp.zeros((3, 7)))

    np.testing.assert_array_equal(after.info["physics_error"], [False, True, True])
    np.testing.assert_array_equal(after.done, [False, True, True])
    speed = np.asarray(after.info["max_speed"])
    assert 0 <= speed[0] < MAX_SPEED and speed[1] > MAX_SPEED and speed[2] == np.inf
    for b in (1, 2):  # the state stays the last good one: no runaway or NaN reaches observations
        np.testing.assert_array_equal(after.data.qpos[b], start.data.qpos[b])
        np.testing.assert_array_equal(after.obs["object_state"][b], start.obs["object_state"][b])
    assert np.all(np.isfinite(np.asarray(after.obs["object_state"])))
    assert not np.array_equal(after.data.qpos[0], start.data.qpos[0])  # the ordinary env did step
