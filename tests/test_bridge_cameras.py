"""Camera policies of a one-camera suite (Bridge: the third-person ``image``, no ``wrist_image``).

Every family that reads images builds for the suite's cameras (``envs.suite_cameras``), initialises on batches
of that camera alone and traces its train step; removing the wrist camera removes exactly its encoder from the
parameter tree, and the two-camera presets keep theirs. Slow: one BC-Transformer step runs for real, and
``train.py --suite bridge`` trains and evaluates a camera policy end to end.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys

import jax
import numpy as np
import optax
import pytest

import envs
from mee_jax.batch import synthetic_batch
from mee_jax.losses import Objective
from mee_jax.models import POLICY_NAMES, VLA_POLICIES, example_batch, make_policy
from mee_jax.models.vla.backbone import observation_token_count
from mee_jax.training.step import AXIS, StepOptions, init_state, make_train_step, train_step_fn

# Shapes, not speed: compile without XLA's optimisations (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("fast_compiles")

REPO = pathlib.Path(__file__).resolve().parents[1]
KEY = jax.random.key(0)
BRIDGE = ("image",)
# A camera's own parameters: its encoder (the small models) or its patch embedding and positions (the VLAs).
AGENT_VIEW = re.compile(r"\['image(_patches|_positions)?'\]")


def _shapes(tree) -> dict[str, tuple[int, ...]]:
    """``{"['params']['observation']['image']['Conv_0']['kernel']": (7, 7, 3, 16), ...}``."""
    return {jax.tree_util.keystr(path): tuple(leaf.shape) for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def _per_device(x):
    """One device's slice of a pmapped argument (a leading axis of 1)."""
    return jax.ShapeDtypeStruct((1, *x.shape), x.dtype)


def test_the_environments_report_the_cameras_their_suites_train_on():
    assert envs.suite_cameras("bridge") == BRIDGE
    for suite in ("spatial", "object", "goal", "long"):
        assert envs.suite_cameras(suite) == ("image", "wrist_image")
    assert tuple(envs.BridgeEnv.camera_names) == BRIDGE  # what the environment renders into its observation
    with pytest.raises(ValueError, match="unknown suite 'kitchen'"):
        envs.suite_cameras("kitchen")


def test_a_camera_set_outside_the_batch_contract_is_refused():
    for cameras in [(), ("wrist_image", "image"), ("image", "image_0"), ["image"]]:
        with pytest.raises(ValueError, match="cameras must be a non-empty tuple"):
            make_policy("bc_transformer", "tiny", cameras=cameras)


def _one_camera(name: str):
    """The tiny ``name`` policy for Bridge's camera, a synthetic batch of 2 windows of that camera alone, and the
    abstract parameters."""
    policy = make_policy(name, "tiny", cameras=BRIDGE)
    c = policy.config
    batch = synthetic_batch(0, batch_size=2, history=c.history, chunk=c.chunk, image_size=c.image_size,
                            cameras=BRIDGE)
    return policy, batch, jax.eval_shape(policy.init, KEY, batch)


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_a_one_camera_policy_drops_exactly_the_wrist_encoder(name):
    one, batch, params = _one_camera(name)
    two = make_policy(name, "tiny")
    c = one.config
    assert two.config.cameras == ("image", "wrist_image")
    abstract = example_batch(c, 2)
    assert "wrist_image" not in batch and "wrist_image" not in abstract
    assert abstract["image"].shape == batch["image"].shape == (2, c.history, c.image_size, c.image_size, 3)
    two_params = jax.eval_shape(two.init, KEY, example_batch(two.config, 2))
    shapes, two_shapes = _shapes(params), _shapes(two_params)
    # Exactly the wrist camera's parameters are gone; the agent view's are those of the two-camera policy.
    assert any("wrist_image" in path for path in two_shapes)
    assert set(shapes) == {path for path in two_shapes if "wrist_image" not in path}
    agent_view = {path: shape for path, shape in shapes.items() if AGENT_VIEW.search(path)}
    assert agent_view and agent_view == {path: two_shapes[path] for path in agent_view}
    if name in VLA_POLICIES:  # one camera's patches: (32 / 8)^2 observation tokens
        assert observation_token_count(c) == (c.image_size // c.patch_size) ** 2
    errors, mask = jax.eval_shape(one.errors, params, batch, KEY)
    assert errors.shape[-2:] == (c.chunk, c.action_dim) and mask.shape == errors.shape[:-1]
    assert (errors.shape, mask.shape) == tuple(x.shape for x in jax.eval_shape(
        two.errors, two_params, example_batch(two.config, 2), KEY))
    observation = {key: value for key, value in batch.items() if key not in ("actions", "action_mask", "task_id")}
    assert jax.eval_shape(one.act, params, observation, KEY).shape == (2, c.chunk, c.action_dim)


# BC-Transformer's step runs for real below; one VLA family traces in the fast tier, the rest (a few seconds of
# tracing each) in the slow one.
@pytest.mark.parametrize("name", [pytest.param(name, marks=() if name == "vla_gr00t" else pytest.mark.slow)
                                  for name in POLICY_NAMES if name != "bc_transformer"])
def test_a_one_camera_train_step_traces_for_every_family(name):
    """The whole train step (loss, gradient, update, diagnostics) on the one-camera batch; shapes only."""
    policy, batch, params = _one_camera(name)
    optimizer = optax.adamw(1e-3)
    step = train_step_fn(policy, optimizer, Objective(loss="tmee"), StepOptions(10, optax.constant_schedule(1e-3), 1))
    state = jax.eval_shape(lambda r, b: init_state(policy, optimizer, r, b), KEY, batch)
    new_state, metrics = jax.eval_shape(jax.pmap(step, axis_name=AXIS), jax.tree.map(_per_device, state),
                                        jax.tree.map(_per_device, batch), _per_device(jax.eval_shape(lambda: KEY)))
    assert _shapes(new_state.params) == {path: (1, *shape) for path, shape in _shapes(params).items()}
    assert metrics["loss"].shape == metrics["mee"].shape == (1,)


@pytest.mark.slow  # compiles the step: about 20 s
def test_a_one_camera_bc_transformer_step_updates_every_parameter_and_acts():
    policy = make_policy("bc_transformer", "tiny", image_size=16, cameras=BRIDGE)
    batch = synthetic_batch(0, batch_size=4, history=policy.history, chunk=policy.chunk, image_size=16,
                            cameras=BRIDGE)
    optimizer = optax.sgd(0.1)
    state = init_state(policy, optimizer, KEY, batch)
    step = make_train_step(policy, optimizer, Objective(loss="tmee", warmup_fraction=0.0),
                           StepOptions(10, optax.constant_schedule(0.1), 1), devices=jax.devices()[:1])
    before = jax.tree.map(np.asarray, state.params)
    new_state, metrics = step(jax.tree.map(lambda x: x[None], state), jax.tree.map(lambda x: x[None], batch),
                              KEY[None])
    assert np.isfinite(float(metrics["loss"][0])) and np.isfinite(float(metrics["mee"][0]))
    changed = jax.tree.map(lambda old, new: not np.array_equal(old, np.asarray(new)[0]), before, new_state.params)
    image_encoder = changed["params"]["observation"]["image"]
    assert all(jax.tree.leaves(image_encoder))  # the camera's encoder learns from its gradient
    observation = {key: value for key, value in batch.items() if key not in ("actions", "action_mask", "task_id")}
    actions = policy.act(state.params, observation, KEY)
    assert actions.shape == (4, policy.chunk, 7) and np.all(np.isfinite(actions))


@pytest.mark.slow
def test_train_py_trains_and_evaluates_a_camera_policy_on_bridge(tmp_path):
    """The user's command: ``train.py --suite bridge`` builds the one-camera dataset (2 demos of each of the 7
    tasks at 16 px), trains a tiny BC-Transformer on it for 3 steps and evaluates it on 1 grid episode per task
    (80 s on 2 shared cores)."""
    run_dir = tmp_path / "run"
    command = [sys.executable, "train.py", "--suite", "bridge", "--observation", "rgb", "--policy", "bc_transformer",
               "--model-preset", "tiny", "--image-size", "16", "--demos-per-task", "2", "--validation-fraction", "0",
               "--steps", "3", "--batch-size", "8", "--log-every", "1", "--validate-every", "0",
               "--checkpoint-every", "3", "--eval-trials", "1", "--physics", "c", "--workdir", str(run_dir)]
    result = subprocess.run(command, cwd=REPO, env={**os.environ, "MEE_JAX_CACHE": str(tmp_path / "cache")},
                            capture_output=True, text=True, check=False, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    dataset = tmp_path / "cache" / "datasets" / "2_demos_val0" / "bridge_16px" / "1.1.0"
    features = json.loads((dataset / "features.json").read_text())
    steps = features["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]
    assert sorted(steps["observation"]["featuresDict"]["features"]) == ["image", "object_state", "state"]
    # Table 2's columns, one episode per task: each rate is 0 or 100.
    header, row = [line for line in result.stdout.splitlines() if "Put Spoon" in line or "bc_transformer + " in line
                   and "[" in line]
    assert header.split() == ["Method", "Put", "Spoon", "Put", "Carrot", "Stack", "Cube", "Put", "Eggplant", "Avg"]
    rates = [float(value) for value in re.findall(r"(\d+\.\d) \[", row)]
    assert len(rates) == 5 and all(rate in (0.0, 100.0) for rate in rates[:4])
    from mee_jax.training.run import load_run

    run = load_run(run_dir)
    assert run.policy.config.cameras == BRIDGE and run.step == 3
    assert "wrist_image" not in str(jax.tree_util.tree_structure(run.params))
