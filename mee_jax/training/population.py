"""A population: P runs trained as one compiled program, the per-device step ``vmap``ped over a member axis.

The members share the policy architecture, the dataset, the batch size and the schedule (everything that shapes
the program), and differ in anything that can be an array (:data:`MEMBER_FIELDS`): the seed (parameter
initialisation and batch order: each member has its own loader and its own step keys, exactly those it would have
alone), the data regime's draws (each member's loader applies its own regime) and the objective's α, σ, σ_w and
switch step (:class:`~mee_jax.losses.ObjectiveWeights`, a ``(P,)`` array for a weight that varies, a compiled-in
constant for one the members share). MSE is α = 0, so MSE members join a population of any MEE kind.

Loss kinds that need other code (T-MEE, Cw-TMEE, Ew-TMEE) are one population each, not a ``lax.switch`` per
member: under ``vmap`` a switch on a per-member index runs every branch for every member, so each member would
pay the N² pairwise pass of every kind in the population.

The step is :func:`mee_jax.training.step.train_step_fn` unchanged, vmapped inside ``shard_map`` over the
loop's mesh: the population's state is replicated, each member's batch split along its windows (global-batch
MEE stays per member), the step counter shared by all members (so the step's ``lax.cond``s on it stay
branches). A member's losses equal those of the same config trained alone (``tests/test_population.py``).

Each member is an ordinary run directory (config.json with its own seed and objective, checkpoints,
metrics.jsonl, TensorBoard, summary.json), so ``eval.py --checkpoint MEMBER_DIR`` and the curve and diagnose
tools work on it unchanged. A member whose loss or gradient turns non-finite is stopped alone: its update is
masked from then on, it is reported in its directory (:data:`STOPPED_FILE`) and no checkpoint is written for it
after its last good state. ``resume`` continues every member from the last step all of them saved.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import signal
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tqdm
from jax.sharding import NamedSharding, PartitionSpec

from mee_jax.data.regimes import DataRegime
from mee_jax.losses import Objective, ObjectiveWeights
from mee_jax.models import Policy
from mee_jax.training import checkpoint, sharding
from mee_jax.training import loop as single
from mee_jax.training.config import TrainConfig
from mee_jax.training.metrics import MetricsWriter
from mee_jax.training.step import (
    Batch,
    Metrics,
    StepOptions,
    TrainState,
    deployed_params,
    init_state,
    optimizer_and_schedule,
    train_step_fn,
)

# The config fields (dotted names) in which members may differ: the seed, the data regime, the objective's
# numbers and its loss (one MEE kind, or mse).
MEMBER_FIELDS = frozenset(
    {"seed", *(f"objective.{name}" for name in ("loss", "alpha", "sigma", "sigma_w", "warmup_fraction",
                                                 "adaptive_sigma_w"))}
    | {f"data.{field.name}" for field in dataclasses.fields(DataRegime)}
)
# Written into a member's run directory when the member is stopped for a non-finite loss or gradient.
STOPPED_FILE = "stopped.json"


def population_objective(configs: Sequence[TrainConfig]) -> Objective:
    """The objective whose code every member runs: the members' one MEE kind (with its granularity and σ_w
    rule), or MSE when all members are MSE. Refuses members that are not one population: any difference
    outside :data:`MEMBER_FIELDS`, two MEE kinds, or MEE members that differ in ``adaptive_sigma_w``."""
    if not configs:
        raise ValueError("a population needs at least one member")
    first = configs[0]
    for index, config in enumerate(configs[1:], 1):
        shared = {name: values for name, values in first.differences(config).items() if name not in MEMBER_FIELDS}
        if shared:
            listed = ", ".join(f"{name} ({a!r} vs {b!r})" for name, (a, b) in sorted(shared.items()))
            raise ValueError(f"population member {index} differs from member 0 in {listed}: only "
                             f"{', '.join(sorted(MEMBER_FIELDS))} may differ within a population")
    mee_members = [config.objective for config in configs if config.objective.loss != "mse"]
    kinds = sorted({objective.loss for objective in mee_members})
    if len(kinds) > 1:
        raise ValueError(f"population members use the losses {', '.join(kinds)}: one MEE kind per population "
                         "(MSE members may join any)")
    if len({objective.adaptive_sigma_w for objective in mee_members}) > 1:
        raise ValueError("population members differ in adaptive_sigma_w: one sigma_w rule per population")
    # The gradient-scale ratio is measured against the objective's own (compiled) numbers, so its members
    # may differ in their seed and data draw only.
    if any(objective.match_gradient_scale for objective in mee_members):
        numbers = {(o.alpha, o.sigma, o.sigma_w, o.warmup_fraction) for o in mee_members}
        if len(numbers) > 1 or len(mee_members) < len(configs):
            raise ValueError("match_gradient_scale members of a population must share alpha, sigma, sigma_w and "
                             "warmup_fraction, and no MSE member may join them")
    return mee_members[0] if mee_members else first.objective


def member_weights(configs: Sequence[TrainConfig], total_steps: int) -> tuple[dict, dict[str, jax.Array]]:
    """The members' :class:`ObjectiveWeights` split into the fields they share (Python numbers, compiled in
    as a single run compiles them) and those that vary (``(P,)`` arrays: float32 α, σ, σ_w, int32 switch
    step). An MSE member's α is 0."""
    weights = [config.objective.weights(total_steps) for config in configs]
    weights = [w._replace(alpha=0.0) if c.objective.loss == "mse" else w for w, c in zip(weights, configs)]
    shared, varying = {}, {}
    for field in ObjectiveWeights._fields:
        values = [getattr(w, field) for w in weights]
        if len(set(values)) == 1:
            shared[field] = values[0]
        else:
            varying[field] = jnp.asarray(values, jnp.int32 if field == "switch_step" else jnp.float32)
    return shared, varying


def _member_axes(ema: bool, base_scale: bool) -> TrainState:
    """vmap axes of a population's train state: every member's parameters, optimizer state, average and
    base-loss weight on axis 0, the step counter shared."""
    return TrainState(step=None, params=0, opt_state=0, ema_params=0 if ema else None,
                      base_scale=0 if base_scale else None)


def population_step_fn(
    member_step: Callable[..., tuple[TrainState, Metrics]], shared_weights: dict, *, ema: bool,
    base_scale: bool = False,
) -> Callable[[TrainState, Batch, jax.Array, dict, jax.Array], tuple[TrainState, Metrics]]:
    """``member_step`` (a :func:`train_step_fn` step) vmapped over the members.

    The result maps (state with (P, ...) leaves and a shared step, batch (P, B, ...), keys (P,), varying
    weights {field: (P,)}, active (P,) bool) to (state, metrics of shape (P,)). An inactive member keeps its
    parameters, optimizer state and average whatever its step computed.
    """

    def one_member(state, batch, rng, varying, active):
        new, metrics = member_step(state, batch, rng, ObjectiveWeights(**shared_weights, **varying))
        kept = jax.tree.map(lambda n, o: jnp.where(active, n, o), (new.params, new.opt_state, new.ema_params),
                            (state.params, state.opt_state, state.ema_params))
        return new.replace(params=kept[0], opt_state=kept[1], ema_params=kept[2]), metrics

    axes = _member_axes(ema, base_scale)
    return jax.vmap(one_member, in_axes=(axes, 0, 0, 0, 0), out_axes=(axes, 0))


def member_batch_sharding(mesh: jax.sharding.Mesh) -> NamedSharding:
    """(P, B, ...) batches: every device holds all members' 1/n of the windows."""
    return NamedSharding(mesh, PartitionSpec(None, *mesh.axis_names))


def make_sharded_population_step(
    policy: Policy, optimizer: optax.GradientTransformation, objective: Objective, options: StepOptions,
    shared_weights: dict, *, mesh: jax.sharding.Mesh,
) -> Callable[[TrainState, Batch, jax.Array, dict, jax.Array], tuple[TrainState, Metrics]]:
    """:func:`population_step_fn` of :func:`train_step_fn` (the arguments of
    :func:`mee_jax.training.step.make_sharded_train_step`, and the members' ``shared_weights``) as one jitted
    ``shard_map`` program over ``mesh``: the state, keys, weights and active flags replicated, the batches split
    along their windows, the state donated. ``check_vma=False`` for the reason
    :func:`mee_jax.training.sharding.shard_step` gives."""
    (axis_name,) = mesh.axis_names
    step = train_step_fn(policy, optimizer, objective, options, axis_name)
    population = population_step_fn(step, shared_weights, ema=options.ema_decay > 0,
                                     base_scale=objective.match_gradient_scale)
    whole, split = PartitionSpec(), PartitionSpec(None, axis_name)
    mapped = jax.shard_map(population, mesh=mesh, in_specs=(whole, split, whole, whole, whole),
                           out_specs=(whole, whole), check_vma=False)
    replicated = sharding.replicated(mesh)
    return jax.jit(mapped, in_shardings=(replicated, member_batch_sharding(mesh), replicated, replicated,
                                         replicated),
                   out_shardings=(replicated, replicated), donate_argnums=(0,))


def stack_members(trees: Sequence) -> object:
    """Member pytrees stacked leaf by leaf into one with a leading member axis."""
    return jax.tree.map(lambda *leaves: np.stack([np.asarray(leaf) for leaf in leaves]), *trees)


def member_state(population: TrainState, index: int) -> TrainState:
    """Member ``index``'s train state (host arrays) of a host copy of the population's state."""
    def pick(tree):
        return jax.tree.map(lambda leaf: leaf[index], tree)

    return TrainState(step=population.step, params=pick(population.params), opt_state=pick(population.opt_state),
                      ema_params=None if population.ema_params is None else pick(population.ema_params),
                      base_scale=None if population.base_scale is None else pick(population.base_scale))


def _stack_states(states: Sequence[TrainState], step: int) -> TrainState:
    """Member states as one population state at ``step`` (shared; a stopped member's own step is ignored)."""
    ema, scaled = states[0].ema_params is not None, states[0].base_scale is not None
    return TrainState(step=jnp.asarray(step, jnp.int32),
                      params=stack_members([s.params for s in states]),
                      opt_state=stack_members([s.opt_state for s in states]),
                      ema_params=stack_members([s.ema_params for s in states]) if ema else None,
                      base_scale=stack_members([s.base_scale for s in states]) if scaled else None)


def _resume_step(managers: Sequence) -> int:
    """The last step every member has a checkpoint of (0: none), where a killed population continues."""
    common = set.intersection(*(set(manager.all_steps()) for manager in managers))
    return max(common, default=0)


def _stopped(run_dir: pathlib.Path) -> bool:
    return (run_dir / STOPPED_FILE).exists()


def _stop_member(run_dir: pathlib.Path, step: int, metrics: dict, index: int, latest: int | None) -> str:
    """Writes :data:`STOPPED_FILE` for a member whose step ``step`` was not finite; returns the report line."""
    bad = {key: float(metrics[key][index]) for key in ("loss", "mse", "mee", "grad_norm") if key in metrics}
    bad = {key: value for key, value in bad.items() if not math.isfinite(value)}
    kept = f"its last good checkpoint is step {latest}" if latest is not None else "it has no checkpoint"
    message = (f"population member {index} ({run_dir}) stopped at step {step}: non-finite "
               f"{', '.join(f'{k}={v}' for k, v in bad.items()) or 'loss'} ({kept}); the others go on")
    # The values as text ("inf", "nan"): JSON has no numbers for them.
    record = {"step": step, "non_finite": {key: str(value) for key, value in bad.items()},
              "last_checkpoint": latest, "message": message}
    (run_dir / STOPPED_FILE).write_text(json.dumps(record, indent=2) + "\n")
    return message


def _prepare_members(configs: Sequence[TrainConfig]):
    """Every member's data (its own loader), and the policy, validator, step count and mesh they share.

    Members of one data regime share its episodes in memory (read and shaped once; a 64-member population of
    seeds holds one copy of the dataset): each gets its own loader over them, with its own seed."""
    by_regime: dict = {}
    prepared = []
    for config in configs:
        if config.data not in by_regime:
            by_regime[config.data] = single._prepare(config)
        dataset_dir, data, policy, validator, total_steps, mesh = by_regime[config.data]
        data = dataclasses.replace(data, loader=dataclasses.replace(data.loader, seed=config.seed))
        prepared.append((dataset_dir, data, policy, validator, total_steps, mesh))
    steps = {total for _, _, _, _, total, _ in prepared}
    if len(steps) != 1:
        raise ValueError(f"population members train for different numbers of steps {sorted(steps)} (a regime "
                         "that changes the dataset's size changes an epoch's: give --steps)")
    stats = {json.dumps(data.stats.to_dict(), sort_keys=True) for _, data, _, _, _, _ in prepared}
    if len(stats) != 1:
        raise ValueError("population members have different normalisation statistics: one dataset per population")
    majority = {tuple(data.regime_record.get("majority_tasks", ())) for _, data, _, _, _, _ in prepared}
    if len(majority) != 1:
        raise ValueError(f"population members have different imbalance majority tasks {sorted(majority)}")
    dataset_dir, _, policy, validator, total_steps, mesh = prepared[0]
    return dataset_dir, [data for _, data, _, _, _, _ in prepared], policy, validator, total_steps, mesh


def default_member_dirs(configs: Sequence[TrainConfig], workdir: str | pathlib.Path | None) -> list[pathlib.Path]:
    """Member run directories: ``workdir/member{index:02d}_seed{seed}`` (a population directory), or one
    default run directory each under the cache (:func:`mee_jax.training.loop.default_workdir`)."""
    if workdir is None:
        named = [single.default_workdir(config) for config in configs]
        return [path.with_name(f"{path.name}_m{index}") for index, path in enumerate(named)]
    return [pathlib.Path(workdir) / f"member{index:02d}_seed{config.seed}" for index, config in enumerate(configs)]


def _member_run_dirs(configs: Sequence[TrainConfig], workdirs: Sequence[str | pathlib.Path] | None,
                     resume: bool) -> list[pathlib.Path]:
    """The members' run directories, checked against their configs (as :func:`mee_jax.training.loop.train`
    checks one) and created."""
    if workdirs is None and resume:
        raise ValueError("--resume needs the --workdir of the population to continue")
    workdirs = default_member_dirs(configs, None) if workdirs is None else [pathlib.Path(w) for w in workdirs]
    if len(workdirs) != len(configs) or len(set(workdirs)) != len(workdirs):
        raise ValueError(f"a population of {len(configs)} members needs as many distinct run directories, got "
                         f"{len(workdirs)} ({len(set(workdirs))} distinct)")
    run_dirs = [single._checked_run_dir(config, workdir, resume) for config, workdir in zip(configs, workdirs)]
    for run_dir in run_dirs:
        single._make_run_dir(run_dir)
    return run_dirs


def _resumed_states(states: list[TrainState], managers: Sequence, active: np.ndarray,
                    resume: bool) -> tuple[list[TrainState], int]:
    """(the members' states, the step to start at): the initial ``states`` at step 0, or with ``resume`` every
    active member restored at its members' latest common checkpoint. A stopped member keeps its initial state,
    masked: it is never saved again."""
    start_step = _resume_step([m for m, alive in zip(managers, active) if alive]) if resume and active.any() else 0
    if start_step == 0:
        return states, 0
    print(f"resuming the population of {len(states)} at step {start_step}")
    return [checkpoint.restore(manager, state, step=start_step)[0] if alive else state
            for manager, state, alive in zip(managers, states, active)], start_step


def _validate_members(validator: Callable, state: TrainState, active: np.ndarray, run_dirs: Sequence[pathlib.Path],
                      final: bool) -> list[dict]:
    """Each active member's held-out metrics (empty for the others); at the ``final`` step each also saves its
    held-out error vectors, as a single run does."""
    held_out = [{} for _ in run_dirs]
    for index in np.flatnonzero(active):
        params = jax.tree.map(lambda leaf, i=index: leaf[i], deployed_params(state))
        vectors = [] if final else None
        held_out[index] = validator(params, vectors)
        if vectors:
            np.save(run_dirs[index] / single.HELD_OUT_ERRORS_FILE, vectors[0].astype(np.float32))
    return held_out


def _log_members(writers: Sequence[MetricsWriter], logged: list[dict], metrics: dict, held_out: list[dict],
                 active: np.ndarray, step: int, examples_per_s: float) -> None:
    """Writes each active member's row of the host ``metrics`` (and its held-out metrics) at ``step`` − 1, and
    keeps it in ``logged`` for the run's summary."""
    for index in np.flatnonzero(active):
        row = {key: float(value[index]) for key, value in metrics.items() if key != "finite"}
        row["examples_per_s"] = examples_per_s
        logged[index] = row | held_out[index]
        writers[index].write(step - 1, logged[index])


def train_population(
    configs: Sequence[TrainConfig],
    workdirs: Sequence[str | pathlib.Path] | None = None,
    resume: bool = False,
) -> list[pathlib.Path]:
    """Trains every config as one member of a population (one program); returns the member run directories,
    each what :func:`mee_jax.training.loop.train` writes for one run (plus :data:`STOPPED_FILE` for a member
    stopped on a non-finite step)."""
    objective = population_objective(configs)
    run_dirs = _member_run_dirs(configs, workdirs, resume)
    dataset_dir, datas, policy, validator, total_steps, mesh = _prepare_members(configs)
    first = configs[0]
    for config, data, run_dir in zip(configs, datas, run_dirs):
        config.save(run_dir / single.CONFIG_FILE)
        (run_dir / single.REGIME_FILE).write_text(json.dumps(data.regime_record, indent=2) + "\n")
    optimizer, learning_rate = optimizer_and_schedule(first, total_steps)
    base_keys = [jax.random.key(config.seed) for config in configs]
    metas = [single._checkpoint_meta(config, data, dataset_dir, total_steps) for config, data in zip(configs, datas)]
    managers = [checkpoint.manager(run_dir, keep=first.keep_checkpoints) for run_dir in run_dirs]

    initialise = jax.jit(lambda key, batch: init_state(policy, optimizer, key, batch, ema=first.ema_decay > 0,
                                                       base_scale=objective.match_gradient_scale))
    states = [initialise(key, {k: v[:1] for k, v in next(data.loader.from_batch(0)).items()})
              for key, data in zip(base_keys, datas)]
    active = np.array([not _stopped(run_dir) for run_dir in run_dirs])
    states, start_step = _resumed_states(states, managers, active, resume)
    if start_step >= total_steps:
        print(f"the population of {len(configs)} finished all {total_steps} steps already: nothing to resume")
        return run_dirs
    shared_weights, varying_weights = member_weights(configs, total_steps)
    options = StepOptions.for_run(first, total_steps, learning_rate,
                                  coupling_tasks=tuple(datas[0].regime_record.get("majority_tasks", ())))
    train_step = make_sharded_population_step(policy, optimizer, objective, options, shared_weights, mesh=mesh)
    state = sharding.replicate(_stack_states(states, start_step), mesh)
    varying_weights = sharding.replicate(varying_weights, mesh)
    step_keys = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(0, None)), out_shardings=sharding.replicated(mesh))
    stacked_keys = jnp.stack(base_keys)
    writers = [MetricsWriter(run_dir, resume_step=start_step) for run_dir in run_dirs]
    streams = [data.loader.from_batch(start_step) for data in datas]
    batch_sharding = member_batch_sharding(mesh)

    def save_all(at_step: int) -> None:
        host = jax.device_get(state)
        for index, (manager, meta) in enumerate(zip(managers, metas)):
            # A member resumed from an earlier common step may have saved this one (or a later one) already.
            if active[index] and at_step > (manager.latest_step() or 0):
                checkpoint.save(manager, at_step, member_state(host, index), meta)

    stop = single._StopFlag()
    previous_handlers = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    progress = tqdm.tqdm(total=total_steps, initial=start_step, desc=f"train x{len(configs)}", unit="step",
                         dynamic_ncols=True)
    step, logged = start_step, [{} for _ in configs]
    window_start, window_steps = time.perf_counter(), 0
    unchecked = None  # (step, metrics) of the last step, checked one step late as the single loop does

    def check_finite(checked_step: int, metrics: Metrics) -> None:
        finite = np.asarray(metrics["finite"])
        for index in np.flatnonzero(active & ~finite):
            active[index] = False
            host = jax.device_get(metrics)
            progress.write(_stop_member(run_dirs[index], checked_step, host, int(index),
                                        managers[index].latest_step()))

    try:
        while step < total_steps:
            if stop.signal_name is not None:
                progress.write(f"{stop.signal_name}: saving every member's checkpoint at step {step} before exiting")
                save_all(step)
                raise SystemExit(130)
            batch = jax.device_put(stack_members([next(stream) for stream in streams]), batch_sharding)
            state, metrics = train_step(state, batch, step_keys(stacked_keys, step), varying_weights,
                                        sharding.replicate(active, mesh))
            if unchecked is not None:
                check_finite(*unchecked)
            unchecked = (step, metrics)
            step += 1
            window_steps += 1
            progress.update(1)
            validating = validator is not None and (step % first.validate_every == 0 or step == total_steps)
            held_out = [{} for _ in configs]
            if validating:
                check_finite(*unchecked)
                held_out = _validate_members(validator, state, active, run_dirs, final=step == total_steps)
            if step % first.log_every == 0 or step == total_steps:
                check_finite(*unchecked)
                rate = window_steps * first.batch_size / (time.perf_counter() - window_start)
                _log_members(writers, logged, jax.device_get(metrics), held_out, active, step, rate)
                window_start, window_steps = time.perf_counter(), 0
            elif validating:
                for index in np.flatnonzero(active):
                    writers[index].write(step - 1, held_out[index])
                    logged[index] |= held_out[index]
            if step % first.checkpoint_every == 0 or step == total_steps:
                check_finite(*unchecked)
                save_all(step)
    finally:
        progress.close()
        for writer in writers:
            writer.close()
        for sig, handler in previous_handlers.items():
            signal.signal(sig, handler)
    for index, run_dir in enumerate(run_dirs):
        if active[index]:
            single.write_summary(run_dir, total_steps, logged[index])
    return run_dirs
