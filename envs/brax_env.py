"""The task suites as brax environments, so brax's wrappers and agents can drive them.

Importing this module registers every suite with brax's registry as ``mee_jax_<suite>``
(``mee_jax_spatial``, ``mee_jax_object``, ``mee_jax_goal``, ``mee_jax_long``); ``import envs`` alone never
imports brax::

    import envs.brax_env  # noqa: F401  (registers the suites)
    from brax import envs as brax_envs

    env = brax_envs.get_environment("mee_jax_spatial")         # or (..., task_id=3): one task only
    env = envs.brax_env.wrap(env, episode_length=env.max_steps)  # Vmap + Episode + AutoReset
    state = env.reset(jax.random.split(jax.random.key(0), 8))  # typed keys, or raw jax.random.PRNGKey ones

Keys: brax's ``EpisodeWrapper`` takes the batch shape from ``rng.shape[:-1]``, the shape of a raw uint32 key
array (..., 2); a typed key array (``jax.random.key``) has no trailing axis, so under ``brax_envs.training.wrap``
alone its step counters get the wrong shape and the first step fails. `wrap` is that same stack behind
`RawKeyWrapper`, which hands brax the raw data of typed keys (``jax.random.key_data``), so both forms work;
the adapter itself takes either form.

`BraxSuiteEnv` adapts one `envs.core.Env` (built with ``render=False``: no cameras) to
``brax.envs.base.Env``. It is not a ``PipelineEnv``: that class steps a brax ``System`` with brax's own
pipeline, while our control step (the mocap action mapping, ``substeps`` physics steps, the divergence guard)
lives in `envs.core.Env.step`, which the adapter calls unchanged. The brax ``State`` it returns:

* ``pipeline_state``: the whole `envs.State` (its ``.data`` is the ``mjx.Data``). The whole state and not only
  the MJX data, because brax's ``AutoResetWrapper`` restores ``pipeline_state`` and ``obs`` of a finished
  episode but leaves ``info`` alone: the env's own bookkeeping (task id, step count, success, last gripper
  command) must be in ``pipeline_state`` for an auto-reset episode to start clean. (That wrapper restarts an
  env from its first state: the same task and layout every time; a fresh ``reset`` draws new ones.)
* ``obs``: (observation_size,) float32 = proprioception (8: TCP position, axis-angle, fingers) ‖ the object
  state (``Env.object_state_dim``, layout ``Env.object_state_layout``) ‖ a one-hot of the task id
  (num_tasks).
* ``reward``: 1.0 at a step where the task's success predicate turns from false to true, else 0.0 (sparse,
  once per episode: success ends the episode, see ``done``).
* ``done``: 1.0 once the task succeeded or the physics diverged (``info["physics_error"]``), else 0.0.
* ``metrics``: ``success`` and ``physics_error`` of this step, float32 (EpisodeWrapper sums them per
  episode).
* ``info``: ``task_id`` int32, ``invalid_action`` and ``physics_error`` bool of the last step (plus whatever
  brax's wrappers add: ``steps``, ``truncation``, ...).

Time limit: the adapter's episodes never end by time. `envs.core.Env.step` sets ``done`` at the suite's own
``max_steps``; the adapter ignores that ``done`` (the env's step counter keeps counting and nothing else reads
it), so brax's ``EpisodeWrapper`` owns the time limit and reports it as ``info["truncation"]``. ``max_steps``
(the suite's limit, which our own evaluation uses) is the natural ``episode_length``.

Domain randomisation: ``sys`` is the ``mjx.Model`` the env simulates with, and assigning it swaps the model
the adapted `envs.core.Env` uses, which is what brax's ``DomainRandomizationVmapWrapper`` does per batch
member. Model fields MJX reads while simulating (friction, masses, damping, gains, ...) can be randomised;
what the env reads from the MuJoCo model at construction (``qpos0``, body and joint ids) cannot.

Rewards, dones and metrics come from the env's own state through `transition`, a pure function of two
`envs.State` (no MJX), so their semantics are testable without compiling a simulation.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from brax import envs as brax_envs
from brax.envs.base import Env as BraxEnv
from brax.envs.base import State as BraxState
from brax.envs.base import Wrapper as BraxWrapper
from mujoco import mjx

import envs
from envs.core import CONTROL_DT
from envs.core import Env as SuiteEnv
from envs.core import State as SuiteState

PREFIX = "mee_jax_"
PROPRIOCEPTION_SIZE = 8  # `envs.robot.proprioception`: TCP position (3), axis-angle (3), finger positions (2)
ACTION_SIZE = 7  # `envs.robot`: LIBERO's delta end-effector action (6) and the gripper command (1)


def flat_observation(suite_obs: dict[str, jax.Array], task_id: jax.Array, num_tasks: int) -> jax.Array:
    """(8 + object_state_dim + num_tasks,) float32: proprioception ‖ object state ‖ one-hot task id.

    One flat vector because brax's agents (and their observation normalisers) expect an array observation.
    """
    one_hot = jax.nn.one_hot(task_id, num_tasks, dtype=jnp.float32)
    return jnp.concatenate([suite_obs["state"], suite_obs["object_state"], one_hot]).astype(jnp.float32)


def transition(previous: SuiteState,
               stepped: SuiteState) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
    """The brax ``reward`` (), ``done`` () and ``metrics`` (each ()) of the env step ``previous`` ->
    ``stepped``.

    ``reward`` is 1.0 only where success turns true; ``done`` is success or a physics error, never the env's
    own time limit (``stepped.done`` is ignored on purpose: brax's EpisodeWrapper owns the time limit).
    """
    success, physics_error = stepped.info["success"], stepped.info["physics_error"]
    reward = (success & ~previous.info["success"]).astype(jnp.float32)
    done = (success | physics_error).astype(jnp.float32)
    return reward, done, _metrics(success, physics_error)


def _metrics(success: jax.Array, physics_error: jax.Array) -> dict[str, jax.Array]:
    return {"success": success.astype(jnp.float32), "physics_error": physics_error.astype(jnp.float32)}


def _info(suite_state: SuiteState) -> dict[str, jax.Array]:
    """The adapter's own ``info`` entries; reset and step must give the same keys and dtypes (brax scans)."""
    return {key: suite_state.info[key] for key in ("task_id", "invalid_action", "physics_error")}


class BraxSuiteEnv(BraxEnv):
    """A task suite behind brax's ``Env`` interface (see the module docstring for the State it returns).

    ``task_id=None``: each ``reset`` draws the task uniformly over the suite's tasks; an int: always that
    task.
    """

    def __init__(self, suite: str = "spatial", task_id: int | None = None):
        self._env = envs.make(suite, render=False)
        if task_id is not None:
            self._env.check_task_id(task_id)
            task_id = int(task_id)
        self.suite = suite
        self.task_id = task_id

    # ----------------------------------------------------------------------------------- brax's interface
    def reset(self, rng: jax.Array) -> BraxState:
        """A new episode: the task (unless fixed) and then the layout, both drawn from ``rng`` ((2,) key)."""
        task_rng, layout_rng = jax.random.split(rng)
        suite_state = self._env.reset(layout_rng, self._draw_task(task_rng))
        zero = jnp.zeros((), jnp.float32)
        info = suite_state.info
        return BraxState(pipeline_state=suite_state, obs=self._observe(suite_state), reward=zero, done=zero,
                         metrics=_metrics(info["success"], info["physics_error"]), info=_info(suite_state))

    def step(self, state: BraxState, action: jax.Array) -> BraxState:
        """One 20 Hz control step with a (7,) action in [-1, 1]; keeps the wrappers' ``info`` entries."""
        stepped = self._env.step(state.pipeline_state, action)
        reward, done, metrics = transition(state.pipeline_state, stepped)
        return state.replace(pipeline_state=stepped, obs=self._observe(stepped), reward=reward, done=done,
                             metrics=metrics, info={**state.info, **_info(stepped)})

    @property
    def observation_size(self) -> int:
        """Counted from the suite's layout (no reset, hence nothing to compile)."""
        return PROPRIOCEPTION_SIZE + self._env.object_state_dim + self._env.num_tasks

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    # ----------------------------------------------------------------------------------- extras
    @property
    def sys(self) -> mjx.Model:
        """The MJX model the env simulates with (what brax's domain randomisation replaces)."""
        return self._env.mjx_model

    @sys.setter
    def sys(self, model: mjx.Model) -> None:
        self._env.mjx_model = model

    @property
    def suite_env(self) -> SuiteEnv:
        """The adapted `envs.core.Env` (instructions, layouts, experts). Not ``env``: brax's wrappers use that
        name for the env they wrap."""
        return self._env

    @property
    def max_steps(self) -> int:
        """The suite's own episode limit, which the adapter does not enforce: pass it as
        ``episode_length``."""
        return self._env.max_steps

    @property
    def num_tasks(self) -> int:
        return self._env.num_tasks

    @property
    def dt(self) -> float:
        """Seconds per ``step`` (20 Hz control)."""
        return CONTROL_DT

    # ----------------------------------------------------------------------------------- internals
    def _draw_task(self, rng: jax.Array) -> jax.Array:
        if self.task_id is not None:
            return jnp.asarray(self.task_id, jnp.int32)
        return jax.random.randint(rng, (), 0, self._env.num_tasks, jnp.int32)

    def _observe(self, suite_state: SuiteState) -> jax.Array:
        return flat_observation(suite_state.obs, suite_state.info["task_id"], self._env.num_tasks)


def raw_key_data(rng: jax.Array) -> jax.Array:
    """``rng`` as raw uint32 key data (..., 2): typed keys (``jax.random.key``) converted, raw keys unchanged.

    Raw key data is read as the default implementation's (threefry); a typed key of another implementation
    would be read wrongly, so it is refused."""
    if not jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return rng
    data = jax.random.key_data(rng)
    if data.shape[-1:] != (2,) or data.dtype != jnp.uint32:
        raise ValueError(f"brax env reset: a {jax.random.key_impl(rng)} key has raw data of shape "
                         f"{data.shape[rng.ndim:]}, not the (2,) uint32 of the default threefry keys brax's "
                         "wrappers take: pass jax.random.key(seed) or jax.random.PRNGKey(seed) keys")
    return data


class RawKeyWrapper(BraxWrapper):
    """The outermost wrapper of `wrap`: ``reset`` takes typed or raw keys and passes raw ones on (brax's
    ``EpisodeWrapper`` reads the batch shape off a raw key array, see the module docstring)."""

    def reset(self, rng: jax.Array) -> BraxState:
        return self.env.reset(raw_key_data(rng))


def wrap(
    env: BraxEnv, episode_length: int, action_repeat: int = 1,
    randomization_fn: Callable[[mjx.Model], tuple[mjx.Model, mjx.Model]] | None = None,
) -> BraxWrapper:
    """``brax.envs.training.wrap`` (Vmap or domain randomisation, Episode, AutoReset; same arguments) behind
    `RawKeyWrapper`, so that its ``reset`` accepts typed keys as well as raw ones."""
    return RawKeyWrapper(brax_envs.training.wrap(env, episode_length=episode_length, action_repeat=action_repeat,
                                                 randomization_fn=randomization_fn))


def register() -> None:
    """Registers ``mee_jax_<suite>`` for every suite (done on import; calling it again is harmless)."""
    for suite in envs.SUITES:
        brax_envs.register_environment(PREFIX + suite, functools.partial(BraxSuiteEnv, suite))


register()
