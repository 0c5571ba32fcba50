"""The data-parallel train step: (train state, batch, rng) → (train state, metrics), per device.

:func:`train_step_fn` is the step of one device, with collectives over an axis name, so that it runs under
``jax.pmap`` (:func:`make_train_step`) and under ``jax.shard_map`` over a mesh (:func:`make_sharded_train_step`,
what the training loop runs) alike.

Each device holds a replica of the state and a 1/n slice of the global batch. Every loss term is a statistic of
the *global* batch (MSE through ``psum``, MEE through an all-gather of the errors: :mod:`mee_jax.losses` with
``axis_name``), computed identically on every device; a device's parameter gradient is then its addend of the
chain rule, and ``psum`` over devices gives the exact gradient of the global loss. One device and n devices
therefore take the same step on the same global batch (up to float reassociation).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import flax
import jax
import jax.numpy as jnp
import optax

from mee_jax import _collectives, diagnostics
from mee_jax.losses import Objective, ObjectiveWeights, error_samples
from mee_jax.models import Policy
from mee_jax.training.augment import augment_observation
from mee_jax.training.config import TrainConfig
from mee_jax.training.sharding import AXIS, shard_step

# Folded into a device's key for the augmentation draws, apart from the policy's own noise draws.
AUGMENT_STREAM = 0x617567

Batch = dict[str, jax.Array]
Metrics = dict[str, jax.Array]


@flax.struct.dataclass
class TrainState:
    """Step counter, parameters, optimizer state and, with ``--ema-decay``, an exponential moving average of
    the parameters, and for an objective with ``match_gradient_scale`` the base loss's weight ``base_scale``
    (1 until the switch step measures it; a pytree, replicated over devices under pmap and shard_map)."""

    step: jax.Array
    params: flax.core.FrozenDict | dict
    opt_state: optax.OptState
    ema_params: flax.core.FrozenDict | dict | None = None
    base_scale: jax.Array | None = None

    def checkpoint_tree(self) -> dict:
        """The state as the dict a checkpoint stores; without an average it is the tree of runs from before
        averages existed (``step``, ``params``, ``opt_state``), so old checkpoints restore into new states."""
        tree = {"step": self.step, "params": self.params, "opt_state": self.opt_state}
        tree = tree if self.ema_params is None else tree | {"ema_params": self.ema_params}
        return tree if self.base_scale is None else tree | {"base_scale": self.base_scale}

    @classmethod
    def from_checkpoint_tree(cls, tree: dict) -> TrainState:
        """The state a :meth:`checkpoint_tree` describes."""
        return cls(step=tree["step"], params=tree["params"], opt_state=tree["opt_state"],
                          ema_params=tree.get("ema_params"), base_scale=tree.get("base_scale"))


def ema_decay_at(decay: float, step: jax.Array) -> jax.Array:
    """The averaging weight of the step that completes step ``step + 1``: ``decay``, ramped up over the
    first steps as min(decay, (1 + step) / (10 + step)) so that the randomly initialised parameters the
    average starts from are forgotten within tens of steps instead of ~1 / (1 − decay)."""
    return jnp.minimum(decay, (1.0 + step) / (10.0 + step))


def deployed_params(state: TrainState):
    """The parameters a run validates and evaluates: the average when it keeps one, else the last step's."""
    return state.params if state.ema_params is None else state.ema_params


def update_ema(ema_params, params, decay: jax.Array):
    """ema ← decay · ema + (1 − decay) · params, leaf by leaf, in each leaf's dtype."""
    return jax.tree.map(lambda e, p: (decay * e + (1.0 - decay) * p).astype(e.dtype), ema_params, params)


def make_optimizer(
    learning_rate: float | optax.Schedule, *, b1: float, b2: float, weight_decay: float, grad_clip: float
) -> optax.GradientTransformation:
    """AdamW, after clipping the global gradient norm when ``grad_clip > 0``."""
    adamw = optax.adamw(learning_rate, b1=b1, b2=b2, weight_decay=weight_decay)
    return optax.chain(optax.clip_by_global_norm(grad_clip), adamw) if grad_clip > 0 else adamw


def learning_rate_schedule(config: TrainConfig, total_steps: int) -> optax.Schedule:
    """The learning rate at each step of a ``total_steps``-step run of a
    :class:`~mee_jax.training.config.TrainConfig`: what the optimizer applies and the train step logs.

    ``constant``: ``learning_rate``, after a linear warm-up from 0 over ``warmup_steps`` (if > 0). ``cosine``:
    optax's ``warmup_cosine_decay_schedule``, 0 -> ``learning_rate`` over ``warmup_steps``, then a cosine
    decay that reaches 0 at ``total_steps``.
    """
    peak, warmup = config.learning_rate, config.warmup_steps
    if config.lr_schedule == "cosine":
        if warmup >= total_steps:
            raise ValueError(f"lr_schedule cosine: warmup_steps {warmup} must be < total steps {total_steps}")
        return optax.warmup_cosine_decay_schedule(0.0, peak, warmup, decay_steps=total_steps, end_value=0.0)
    if warmup > 0:
        return optax.linear_schedule(0.0, peak, warmup)  # then constant at the peak
    return optax.constant_schedule(peak)


def optimizer_and_schedule(
    config: TrainConfig, total_steps: int
) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """The optimizer of a ``total_steps``-step run of a :class:`~mee_jax.training.config.TrainConfig` and the
    learning rate it applies at each step (:func:`learning_rate_schedule`, what the train step logs): one
    source for both, so the logged rate is the applied one.

    A constant rate without warm-up is passed to the optimizer as a number, so the optimizer state (and the
    checkpoints) of such runs stay those of runs from before schedules existed; a schedule adds a step count to
    the state. The state's structure never depends on ``total_steps``.
    """
    schedule = learning_rate_schedule(config, total_steps)
    rate = config.learning_rate if config.lr_schedule == "constant" and config.warmup_steps == 0 else schedule
    optimizer = make_optimizer(
        rate, b1=config.b1, b2=config.b2, weight_decay=config.weight_decay, grad_clip=config.grad_clip
    )
    return optimizer, schedule


def optimizer_for(config: TrainConfig, total_steps: int | None = None) -> optax.GradientTransformation:
    """The optimizer of :func:`optimizer_and_schedule` alone. Restoring a checkpoint needs only the state's
    structure, so ``total_steps`` may be left out: the schedule then gets a stand-in horizon."""
    return optimizer_and_schedule(config, config.warmup_steps + 1 if total_steps is None else total_steps)[0]


def init_state(
    policy: Policy, optimizer: optax.GradientTransformation, rng: jax.Array, batch: Batch, *, ema: bool = False,
    base_scale: bool = False,
) -> TrainState:
    """Step 0: fresh parameters, their optimizer state, with ``ema`` an average equal to them and with
    ``base_scale`` (an objective with ``match_gradient_scale``) a base-loss weight of 1."""
    params = policy.init(rng, batch)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=optimizer.init(params),
                      ema_params=jax.tree.map(jnp.copy, params) if ema else None,
                      base_scale=jnp.ones((), jnp.float32) if base_scale else None)


def gradient_scale_ratio(grad_of: Callable[[Objective], optax.Updates], objective: Objective) -> jax.Array:
    """r = ‖∇(base + α·MEE)‖ / ‖∇base‖ of a ``match_gradient_scale`` objective, the weight its base loss trains
    with from the switch step on. ``grad_of(o)`` is the (device-summed) parameter gradient of objective ``o``
    on the step's batch, evaluated as if at the switch step."""
    reference, base = objective.gradient_scale_references()
    return (optax.tree.norm(grad_of(reference)) / optax.tree.norm(grad_of(base))).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class StepOptions:
    """Everything a train step needs besides the policy, the optimizer and the objective: the run's length and
    learning rate, when it logs its diagnostics, its augmentation and its parameter average. One value for the
    per-device step and all the programs built from it (:func:`make_train_step`,
    :func:`make_sharded_train_step`, :func:`mee_jax.training.population.make_sharded_population_step`)."""

    total_steps: int
    """The run's number of steps: the objective's MSE → MSE + α·MEE switch is a fraction of it, and its last
    step is always a logged one."""
    learning_rate: optax.Schedule
    """The schedule the optimizer applies (:func:`optimizer_and_schedule` returns the two), logged as the
    ``learning_rate`` metric."""
    entropy_every: int
    """The error entropy (``diagnostics.renyi_entropy`` of the global errors, the paper's entropy curve) costs
    one more pairwise pass, so it is computed only at the steps the loop logs (every ``entropy_every``-th
    completed step, and the last) and NaN in between."""
    augment_shift: int = 0
    """Pads the camera images by this many pixels and crops them back at a random offset per window (0: no
    shift; :func:`mee_jax.training.augment.augment_observation`)."""
    color_jitter: float = 0.0
    """Scales brightness, contrast and saturation by random factors in [1 - it, 1 + it] per window (0: no
    jitter; :func:`mee_jax.training.augment.color_jitter`)."""
    coupling_tasks: tuple[int, ...] = ()
    """The majority tasks of an imbalance regime: the logged steps then also get Proposition 4's
    ``coupling_ratio`` R_B of the minority tasks' errors (B) to the majority's (A) in the global batch, at the
    objective's σ (NaN when the batch lacks either group). Empty: no coupling metric."""
    ema_decay: float = 0.0
    """> 0: the state must hold an average (``init_state(..., ema=True)``), updated after every finite step
    with the weight :func:`ema_decay_at`; it never feeds back into training."""

    @classmethod
    def for_run(cls, config: TrainConfig, total_steps: int, learning_rate: optax.Schedule,
                coupling_tasks: tuple[int, ...]) -> StepOptions:
        """The options of a ``total_steps``-step run of ``config``, logging its entropy every ``log_every``
        steps, with the majority tasks ``coupling_tasks`` of its data regime."""
        return cls(total_steps=total_steps, learning_rate=learning_rate, entropy_every=config.log_every,
                   augment_shift=config.augment_shift, color_jitter=config.color_jitter,
                   coupling_tasks=coupling_tasks, ema_decay=config.ema_decay)


def train_step_fn(
    policy: Policy, optimizer: optax.GradientTransformation, objective: Objective, options: StepOptions,
    axis_name: str = AXIS,
) -> Callable[[TrainState, Batch, jax.Array], tuple[TrainState, Metrics]]:
    """The per-device step (to be ``pmap``ped or ``shard_map``ped with ``axis_name``; see
    :func:`make_train_step` and :func:`make_sharded_train_step`), as ``options`` (:class:`StepOptions`) set
    it.

    ``rng`` is the step's key, identical on every device; each device folds in its index for its own noise
    draws (generative heads) and, when ``options.augment_shift`` or ``options.color_jitter`` is set, for the
    image augmentation of its windows.

    The step's optional fourth argument, ``weights`` (:class:`~mee_jax.losses.ObjectiveWeights`), replaces the
    objective's α, σ, σ_w and switch step by (traced) arrays, for the members of a population
    (:mod:`mee_jax.training.population`); left out, the objective's Python numbers are compiled in.
    """

    def step(
        state: TrainState, batch: Batch, rng: jax.Array, weights: ObjectiveWeights | None = None
    ) -> tuple[TrainState, Metrics]:
        if (options.ema_decay > 0) != (state.ema_params is not None):
            raise ValueError(f"ema_decay {options.ema_decay} needs a state with an average (init_state(..., "
                             "ema=True)) and a state with an average needs ema_decay > 0")
        device_rng = jax.random.fold_in(rng, jax.lax.axis_index(axis_name))
        if options.augment_shift or options.color_jitter:
            augment_rng = jax.random.fold_in(device_rng, AUGMENT_STREAM)
            batch = augment_observation(batch, augment_rng, options.augment_shift, options.color_jitter)

        base_scale = state.base_scale
        if objective.match_gradient_scale:
            if base_scale is None:
                raise ValueError("match_gradient_scale needs a state with a base scale (init_state(..., base_scale=True))")
            switch = objective.switch_step(options.total_steps)

            def grad_of(reference: Objective) -> optax.Updates:
                def reference_loss(params):
                    errors, mask = policy.errors(params, batch, device_rng)
                    return reference(errors, mask, step=switch, total_steps=options.total_steps,
                                     axis_name=axis_name)[0]

                return jax.lax.psum(jax.grad(reference_loss)(state.params), axis_name)

            base_scale = jax.lax.cond(state.step == switch, lambda: gradient_scale_ratio(grad_of, objective),
                                      lambda: base_scale)
        scale_option = {} if base_scale is None else {"base_scale": base_scale}

        def loss_fn(params):
            errors, mask = policy.errors(params, batch, device_rng)
            total, terms = objective(errors, mask, step=state.step, total_steps=options.total_steps,
                                     axis_name=axis_name, weights=weights, **scale_option)
            if getattr(policy, "base_loss", "mse") == "l1":  # a policy that names no base loss trains the objective's
                total, terms = with_l1_base(terms, errors, mask, axis_name)
            return total, (terms, errors, mask)

        (total, (terms, errors, mask)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        grads = jax.lax.psum(grads, axis_name)
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        # A non-finite loss or gradient leaves the state as it was (the loop then stops with an error), so that
        # NaN never reaches the parameters or a checkpoint.
        finite = jnp.isfinite(total) & jnp.isfinite(grad_norm)
        params, opt_state = jax.tree.map(
            lambda new, old: jnp.where(finite, new, old), (params, opt_state), (state.params, state.opt_state)
        )
        ema_params = state.ema_params
        if ema_params is not None:
            # A skipped step keeps the average too.
            decay = jnp.where(finite, ema_decay_at(options.ema_decay, state.step), 1.0)
            ema_params = update_ema(ema_params, params, decay)

        sigma = objective.sigma if weights is None else weights.sigma

        def entropy(_):
            samples, sample_mask = error_samples(errors, mask, granularity=objective.granularity)
            flat = jax.lax.all_gather(samples.reshape(-1, samples.shape[-1]), axis_name, tiled=True)
            flat_mask = jax.lax.all_gather(sample_mask.reshape(-1), axis_name, tiled=True)
            return diagnostics.renyi_entropy(flat, sigma=sigma, where=flat_mask)

        def coupling(_):
            samples, sample_mask = error_samples(errors, mask, granularity=objective.granularity)
            in_majority = jnp.isin(batch["task_id"], jnp.asarray(options.coupling_tasks))
            majority = _broadcast_windows(in_majority, sample_mask.shape)
            flat = jax.lax.all_gather(samples.reshape(-1, samples.shape[-1]), axis_name, tiled=True)
            kept = jax.lax.all_gather(sample_mask.reshape(-1), axis_name, tiled=True)
            in_a = jax.lax.all_gather(majority.reshape(-1), axis_name, tiled=True)
            return diagnostics.coupling_ratio(flat, flat, sigma=sigma, where_a=kept & in_a,
                                              where_b=kept & ~in_a)

        completed = state.step + 1
        is_logged_step = (completed % options.entropy_every == 0) | (completed == options.total_steps)
        if options.coupling_tasks:
            coupling_metrics = {"coupling_ratio": jax.lax.cond(is_logged_step, coupling,
                                                               lambda _: jnp.float32(jnp.nan), None)}
        else:
            coupling_metrics = {}
        metrics = {
            **coupling_metrics,
            **terms,
            "grad_norm": grad_norm,
            "finite": finite,
            "learning_rate": jnp.asarray(options.learning_rate(state.step), jnp.float32),
            "error_entropy": jax.lax.cond(
                is_logged_step, entropy, lambda _: jnp.float32(jnp.nan), None
            ),
        }
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema_params,
                          base_scale=base_scale), metrics

    return step


def with_l1_base(terms: Metrics, errors: jax.Array, mask: jax.Array, axis_name: str | None
                 ) -> tuple[jax.Array, Metrics]:
    """The objective's total with its MSE replaced by the mean absolute error of the kept errors (errors (..., K,
    D), mask (..., K)) over the global batch: L1 + α·MEE, the OFT family's loss. ``terms`` keeps ``mse`` as a
    diagnostic and gains ``l1``."""
    kept = jnp.where(mask[..., None], jnp.abs(errors), 0.0)
    total_abs, count = jnp.sum(kept), jnp.sum(mask, dtype=kept.dtype) * errors.shape[-1]
    if axis_name is not None:
        # The gradient of the global sum w.r.t. this device's addend is the cotangent (as the MSE's is).
        total_abs, count = _collectives.sum_replicated(total_abs, axis_name), jax.lax.psum(count, axis_name)
    l1 = total_abs / jnp.maximum(count, 1)
    total = l1 + terms["mee_weight"] * terms["mee"]
    return total, {**terms, "loss": total, "l1": l1}


def _broadcast_windows(per_window: jax.Array, sample_shape: tuple[int, ...]) -> jax.Array:
    """A (B,) per-window flag spread over error samples of shape (B, ...) or (R, B, ...) (generative heads put
    their noise draws first)."""
    windows = per_window.shape[0]
    axis = 0 if sample_shape[0] == windows else 1
    if len(sample_shape) <= axis or sample_shape[axis] != windows:
        raise ValueError(f"cannot align {windows} windows with error samples of shape {sample_shape}")
    shape = [1] * len(sample_shape)
    shape[axis] = windows
    return jnp.broadcast_to(per_window.reshape(shape), sample_shape)


def make_train_step(
    policy: Policy, optimizer: optax.GradientTransformation, objective: Objective, options: StepOptions,
    axis_name: str = AXIS, *, devices: Sequence[jax.Device] | None = None,
) -> Callable[[TrainState, Batch, jax.Array], tuple[TrainState, Metrics]]:
    """The step of :func:`train_step_fn` (same arguments) ``pmap``ped over ``devices`` (default: all local
    devices) along ``axis_name``, with the state donated.

    Inputs carry a leading device axis: the replicated state (``flax.jax_utils.replicate``), the batch split
    with ``mee_jax.data.loader.split_for_devices``, and the step key replicated.
    """
    step = train_step_fn(policy, optimizer, objective, options, axis_name)
    return jax.pmap(step, axis_name=axis_name, devices=devices, donate_argnums=(0,))


def make_sharded_train_step(
    policy: Policy, optimizer: optax.GradientTransformation, objective: Objective, options: StepOptions, *,
    mesh: jax.sharding.Mesh,
) -> Callable[[TrainState, Batch, jax.Array], tuple[TrainState, Metrics]]:
    """The step of :func:`train_step_fn` (same arguments; the axis is the mesh's) as one ``jax.jit`` program
    over ``mesh`` with ``jax.shard_map`` (:func:`mee_jax.training.sharding.shard_step`), the state donated.

    Inputs and outputs keep their global shapes: the state and the step key replicated
    (:func:`mee_jax.training.sharding.replicate`), the batch of B windows split along B over the mesh (host
    arrays are split by the program itself), the metrics scalars. Same step as :func:`make_train_step` on the
    same devices, and as one device up to float reassociation.
    """
    (axis_name,) = mesh.axis_names
    return shard_step(train_step_fn(policy, optimizer, objective, options, axis_name), mesh)
