"""`envs.physics_c` and `envs.physics` without any compiled program: the batch physics against MuJoCo C stepped
by hand, the fields the JAX side reads against those the C engine fills, and the engine choice.

(The rollouts, MJX against C per suite, the experts and determinism: ``tests/test_rollout_c.py``, slow tier.)
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from jax._src.interpreters import partial_eval  # dce_jaxpr: which inputs a traced function uses

import envs
from envs import experts, physics, physics_c
from envs.physics_c import BatchPhysics

NUM_ENVS = 3
SUBSTEPS = 10


@pytest.fixture(scope="module")
def spatial():
    return envs.make("spatial", image_size=8)


def _scattered_states(env, num, seed):
    """(qpos, qvel, mocap_pos, mocap_quat, ctrl) of ``num`` states: the model's defaults with every free object
    moved to a random spot on the table (resting on it or sunk into it by up to 2 cm, so it touches)."""
    rng = np.random.default_rng(seed)
    model = env.mj_model
    qpos = np.tile(model.qpos0, (num, 1))
    for address in env.tables.objects.qpos_adr:
        qpos[:, address:address + 3] = rng.uniform([-0.2, -0.25, 0.0], [0.2, 0.25, 0.02], (num, 3))
    data = mujoco.MjData(model)
    return (qpos, np.zeros((num, model.nv)), np.tile(data.mocap_pos, (num, 1, 1)),
            np.tile(data.mocap_quat, (num, 1, 1)), np.zeros((num, model.nu)))


def test_batch_physics_steps_as_mujoco_c_does(spatial):
    """Each environment's arrays after two control steps equal (to float32) MuJoCo C stepped by hand from the
    same state with the same controls; an inactive environment is neither stepped nor changed."""
    model = spatial.mj_model
    start = _scattered_states(spatial, NUM_ENVS, seed=0)
    rng = np.random.default_rng(1)
    controls = [(start[2] + rng.normal(0, 0.01, start[2].shape), start[3],
                 rng.uniform(-0.01, 0.04, (NUM_ENVS, model.nu))) for _ in range(2)]
    active = np.array([True, False, True])
    with BatchPhysics(model, NUM_ENVS, contact_slots=64, cameras=True, threads=2) as batch:
        batch.load(*start)
        loaded = batch.arrays
        for mocap_pos, mocap_quat, ctrl in controls:
            max_speed, error = batch.step(mocap_pos, mocap_quat, ctrl, active, SUBSTEPS)
        arrays = batch.arrays
    assert not error.any()
    for index in range(NUM_ENVS):
        data = mujoco.MjData(model)
        data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = start[0][index], start[2][index], start[3][index]
        mujoco.mj_forward(model, data)
        speed = 0.0
        for mocap_pos, mocap_quat, ctrl in controls if active[index] else []:
            data.mocap_pos[:], data.mocap_quat[:], data.ctrl[:] = mocap_pos[index], mocap_quat[index], ctrl[index]
            speed = 0.0
            for _ in range(SUBSTEPS):
                mujoco.mj_step(model, data)
                speed = max(speed, np.abs(data.qvel).max())
        for name in physics_c.LIVE_FIELDS + physics_c.CAMERA_FIELDS:
            np.testing.assert_array_equal(arrays[name][index].reshape(-1),
                                          getattr(data, name).astype(np.float32).reshape(-1), err_msg=name)
        assert max_speed[index] == np.float32(speed)
        touching = {tuple(sorted(c.geom)) for c in data.contact[:data.ncon]}
        held = arrays["contact_dist"][index] < physics_c.NO_CONTACT_DISTANCE
        assert {tuple(sorted(pair)) for pair in arrays["contact_geom"][index][held]} == touching
        assert held.sum() == data.ncon
    assert any(data.ncon for data in batch.datas)  # the objects rest on something: contacts were compared
    for name in loaded:
        np.testing.assert_array_equal(arrays[name][1], loaded[name][1], err_msg=name)


def test_contacts_beyond_the_slots_keep_the_most_penetrating(spatial):
    model = spatial.mj_model
    with BatchPhysics(model, 1, contact_slots=2, cameras=False, threads=1) as batch:
        batch.load(*_scattered_states(spatial, 1, seed=2))
        data = mujoco.MjData(model)
        state = _scattered_states(spatial, 1, seed=2)
        data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = state[0][0], state[2][0], state[3][0]
        mujoco.mj_forward(model, data)
        assert data.ncon > 2
        np.testing.assert_array_equal(batch.arrays["contact_dist"][0],
                                      np.sort(data.contact.dist).astype(np.float32)[:2])


def test_a_diverging_environment_is_flagged_and_keeps_its_arrays(spatial):
    """A speed past ``MAX_SPEED`` ends the step as an error, and the arrays stay the last good ones."""
    model = spatial.mj_model
    start = list(_scattered_states(spatial, 2, seed=3))
    start[1][0, :] = 5e3  # qvel far past the bound
    with BatchPhysics(model, 2, contact_slots=64, cameras=False, threads=2) as batch:
        batch.load(*start)
        before = batch.arrays
        max_speed, error = batch.step(start[2], start[3], start[4], np.ones(2, bool), SUBSTEPS)
        assert error.tolist() == [True, False]
        assert max_speed[0] > envs.core.MAX_SPEED
        np.testing.assert_array_equal(batch.arrays["qpos"][0], before["qpos"][0])
        assert not np.array_equal(batch.arrays["qpos"][1], before["qpos"][1])


def _used_data_fields(function, state) -> set[str]:
    """Names of the ``state.data`` leaves (``contact.*`` for ``data._impl.contact``) that ``function(state)``
    reads: the inputs its jaxpr keeps once dead code is removed."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(state.data)
    names = [jax.tree_util.keystr(path).replace("._impl.contact", "contact").lstrip(".") for path, _ in leaves]

    def on_leaves(*values):
        data = jax.tree_util.tree_unflatten(treedef, values)
        return jax.tree.leaves(function(state.replace(data=data)))

    closed = jax.make_jaxpr(on_leaves)(*[leaf for _, leaf in leaves])
    _, used = partial_eval.dce_jaxpr(closed.jaxpr, used_outputs=True)
    return {name for name, keep in zip(names, used) if keep}


def test_the_jax_side_reads_only_the_fields_the_c_engine_fills(spatial):
    """The action's controls, the observations with both cameras, the predicates and the expert, traced for one
    environment: every ``mjx.Data`` field they read is one `BatchPhysics` fills."""
    state = jax.eval_shape(spatial.reset, jax.random.PRNGKey(0), jnp.int32(0))
    state = jax.tree.map(lambda leaf: jnp.zeros(leaf.shape, leaf.dtype), state)
    expert = experts.expert_policy(spatial)

    def everything(state):
        data, action, invalid = spatial.command(state, jnp.full(7, 0.1))
        concluded = spatial.conclude_step(state, data, jnp.zeros(()), jnp.zeros((), bool), action, invalid)
        carry, expert_action = expert.step(expert.init(1), jax.tree.map(lambda leaf: leaf[None], state),
                                           jax.random.PRNGKey(0))
        return data.mocap_pos, data.mocap_quat, data.ctrl, concluded.obs, concluded.info, carry, expert_action

    filled = set(physics_c.LIVE_FIELDS + physics_c.CAMERA_FIELDS) | {"contact.geom", "contact.dist"}
    used = _used_data_fields(everything, state)
    assert used <= filled, used - filled
    # The check can fail: these are read (positions by everything, contacts by the predicates, cameras by render).
    assert {"xpos", "qpos", "contact.dist", "cam_xpos", "geom_xmat"} <= used


def test_the_engine_choice():
    assert physics.resolve(None) == ("c" if jax.default_backend() == "cpu" else "mjx")
    assert physics.resolve("mjx") == "mjx"
    with pytest.raises(ValueError, match="physics must be one of .*'bullet'"):
        physics.resolve("bullet")
    from envs import rollout, rollout_c

    assert physics.rollout_function("c") is rollout_c.rollout
    assert physics.rollout_function("mjx") is rollout.rollout
