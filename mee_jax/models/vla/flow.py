"""Flow matching as the VLA families define it: each family's straight path between noise and actions, its
time distribution, its Euler sampler, and the policy that trains and runs a flow head (GR00T, pi0, DS-VLA).

The two conventions differ in which end of the path is data:

* GR00T (Isaac-GR00T's flow-matching action head): ``x_t = t * actions + (1 - t) * noise``, so t = 1 is data;
  ``t = (0.999 - s) / 0.999`` with ``s ~ Beta(1.5, 1)``; the velocity target is ``actions - noise``;
  inference integrates from t = 0 to 1.
* pi0 (openpi): ``x_t = t * noise + (1 - t) * actions``, so t = 1 is noise; ``t = 0.999 * s + 0.001``; the
  target is ``noise - actions``; inference integrates from t = 1 to 0.

The loss sees the velocity error ``prediction - target`` (the authors attach MEE to it), over the real action
dimensions only: a head that works on padded actions (pi0) never hands its padding to the loss.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import linen as nn

from mee_jax.models.policy import Batch, Params, Policy, observation_of, step_mask
from mee_jax.models.vla.backbone import VLAConfig

TIME_BETA = (1.5, 1.0)  # both families draw their time from Beta(1.5, 1), which favours the noisy end
TIME_SCALE = 0.999


@dataclasses.dataclass(frozen=True)
class FlowConvention:
    """One family's path. ``noise_time`` is the time of pure noise (0 for GR00T, 1 for pi0); data is at the
    other end."""

    noise_time: float

    def sample_time(self, rng: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        """Training times (shape,): GR00T's ``(0.999 - s) / 0.999`` or pi0's ``0.999 * s + 0.001``, s ~ Beta(1.5, 1)."""
        s = jax.random.beta(rng, *TIME_BETA, shape)
        if self.noise_time == 0.0:
            return (TIME_SCALE - s) / TIME_SCALE
        return TIME_SCALE * s + (1.0 - TIME_SCALE)

    def path(self, actions: jax.Array, noise: jax.Array, time: jax.Array) -> jax.Array:
        """x_t (..., K, D) of actions and noise (..., K, D) at time (...)."""
        toward_noise = time if self.noise_time == 1.0 else 1.0 - time
        toward_noise = toward_noise[..., None, None]
        return toward_noise * noise + (1.0 - toward_noise) * actions

    def target(self, actions: jax.Array, noise: jax.Array) -> jax.Array:
        """The velocity dx_t/dt of the path: ``noise - actions`` (pi0) or ``actions - noise`` (GR00T)."""
        return noise - actions if self.noise_time == 1.0 else actions - noise


GR00T_PATH = FlowConvention(noise_time=0.0)
PI0_PATH = FlowConvention(noise_time=1.0)


def euler_integrate(velocity: Callable[[jax.Array, jax.Array], jax.Array], start: jax.Array, steps: int,
                    start_time: float, end_time: float) -> jax.Array:
    """``steps`` equal Euler steps of dx/dt = velocity(x, t) from ``start`` (N, ...) at ``start_time`` to
    ``end_time``; ``velocity`` gets x and the times (N,)."""
    dt = (end_time - start_time) / steps

    def step(i, x):
        return x + dt * velocity(x, jnp.full(x.shape[:1], start_time + i * dt, jnp.float32))

    return jax.lax.fori_loop(0, steps, step, start)


@dataclasses.dataclass(frozen=True)
class FlowConfig(VLAConfig):
    """Attributes (beyond ``VLAConfig``): repeats: R, noise draws per sample and step (GR00T repeats its batch
    4 times with different noise); integration_steps: Euler steps of ``act`` (GR00T 4, pi0 10)."""

    repeats: int
    integration_steps: int

    @property
    def model_action_dim(self) -> int:
        """The action width the head works on (pi0 pads it; the others use ``action_dim``)."""
        return self.action_dim


class FlowModule(nn.Module):
    """A backbone and a flow head: subclasses define ``encode(observation) -> context`` (a pytree of (B, ...)
    arrays, the proprioception included) and ``velocity(context, noisy (N, K, Dm), time (N,)) -> (N, K, Dm)``."""

    def __call__(self, observation: Batch, noisy: jax.Array, time: jax.Array) -> jax.Array:
        """The training forward: one backbone pass for R noise draws. noisy (R, B, K, Dm), time (R, B) ->
        velocity (R, B, K, Dm)."""
        repeats, b = time.shape
        context = self.encode(observation)
        context = jax.tree.map(
            lambda a: jnp.broadcast_to(a[None], (repeats, *a.shape)).reshape(repeats * b, *a.shape[1:]), context
        )
        velocity = self.velocity(context, noisy.reshape(repeats * b, *noisy.shape[2:]), time.reshape(-1))
        return velocity.reshape(noisy.shape)


@dataclasses.dataclass(frozen=True)
class FlowPolicy(Policy):
    """A flow head on the backbone. ``errors`` returns the velocity errors (R, B, 1, K, D) of the one history
    step over the real action dimensions, with their (R, B, 1, K) mask.

    Attributes (beyond ``Policy``): convention: the family's path (``GR00T_PATH`` or ``PI0_PATH``).
    """

    convention: FlowConvention

    def init(self, rng: jax.Array, batch: Batch) -> Params:
        c = self.config
        b = batch["obs_mask"].shape[0]
        return self.module.init(rng, observation_of(batch), jnp.zeros((c.repeats, b, c.chunk, c.model_action_dim)),
                                jnp.zeros((c.repeats, b)))

    def velocity_errors(self, params: Params, batch: Batch, noise: jax.Array, time: jax.Array) -> jax.Array:
        """prediction - target (R, B, K, D) for given noise (R, B, K, Dm) and times (R, B), over the real
        dimensions (padded action dimensions are zero in the actions and dropped from the errors); the errors
        of masked chunk steps are meaningless and masked by ``errors``."""
        c = self.config
        # Chunk steps past the episode end enter the head as pure noise: their actions cannot reach the kept
        # errors through attention.
        actions = jnp.where(step_mask(batch)[:, -1, :, None], batch["actions"][:, -1], 0.0)  # (B, K, D)
        actions = jnp.pad(actions, ((0, 0), (0, 0), (0, c.model_action_dim - c.action_dim)))
        actions = jnp.broadcast_to(actions, noise.shape)
        velocity = self.module.apply(params, observation_of(batch), self.convention.path(actions, noise, time), time)
        return (velocity - self.convention.target(actions, noise))[..., : c.action_dim]

    def errors(self, params: Params, batch: Batch, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        c = self.config
        b = batch["obs_mask"].shape[0]
        noise_rng, time_rng = jax.random.split(rng)
        noise = jax.random.normal(noise_rng, (c.repeats, b, c.chunk, c.model_action_dim))
        time = self.convention.sample_time(time_rng, (c.repeats, b))
        mask = jnp.broadcast_to(step_mask(batch)[:, -1], (c.repeats, b, c.chunk))
        return self.velocity_errors(params, batch, noise, time)[:, :, None], mask[:, :, None]

    def act(self, params: Params, observation: Batch, rng: jax.Array) -> jax.Array:
        """``integration_steps`` Euler steps from Gaussian noise drawn with ``rng`` (B, K, D)."""
        c = self.config
        context = self.module.apply(params, observation_of(observation), method="encode")
        start = jax.random.normal(rng, (observation["obs_mask"].shape[0], c.chunk, c.model_action_dim))
        velocity = lambda x, t: self.module.apply(params, context, x, t, method="velocity")
        end = euler_integrate(velocity, start, c.integration_steps, self.convention.noise_time,
                              1.0 - self.convention.noise_time)
        return end[..., : c.action_dim]
