"""The one typed config of a training run, its presets, and the command line built from it.

Every field of :class:`TrainConfig` is a flag of ``train.py``, named by its dotted name: ``--batch-size 64`` for a
top-level field, ``--objective.alpha 1`` and ``--data.few-shot-fraction 0.2`` for a field of the two nested configs,
declared once where they are used: ``objective`` (:class:`~mee_jax.losses.Objective`) and ``data``
(:class:`~mee_jax.data.regimes.DataRegime`, the regime of the training split). Each flag's help is the field's
attribute docstring. ``--preset`` picks the config the flags override (:data:`PRESET_FACTORIES`;
:func:`paper_small` takes the suite and the policy). In code, :meth:`TrainConfig.override` takes the same dotted
names (``config.override({"objective.alpha": 0.5, "steps": 6})``), as do the study's ``--set`` keys.

The resolved config is written as ``config.json`` next to the run's checkpoints (nested like the dataclasses),
and :meth:`TrainConfig.from_dict` reads it back (eval.py does), as well as the flat layout with every field at the
top level (:data:`FLAT_LAYOUT_NAMES`).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import functools
import inspect
import itertools
import json
import math
import pathlib
import re
import textwrap
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

from envs import SUITES
from envs.physics import PHYSICS
from mee_jax import watchdog
from mee_jax.batch import OBSERVATION_MODES
from mee_jax.data.disk_store import DATA_SOURCES
from mee_jax.data.layout import check_layout_name
from mee_jax.data.noise import ACTION_NOISE_DRAWS, ACTION_NOISES, IMAGE_NOISES
from mee_jax.data.regimes import IMBALANCE_TASKS, DataRegime
from mee_jax.losses import BASE_LOSSES, GRANULARITIES, OBJECTIVE_LOSSES, Objective
from mee_jax.models import (
    GENERATIVE_POLICIES,
    POLICY_NAMES,
    PRESET_NAMES,
    REGRESSION_POLICIES,
    make_policy,
    presets_of,
)

LR_SCHEDULES = ("constant", "cosine")

# The nested configs of a TrainConfig: field name -> type. Their fields are named ``group.field``.
NESTED_CONFIGS: dict[str, type] = {"data": DataRegime, "objective": Objective}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """What to train, on what data, with which objective, for how long.

    Each field's documentation follows it (the help of its ``train.py`` flag). The defaults follow the paper;
    where the authors' code differs, a field picks the authors' variant (``objective.granularity`` chunk or
    window, ``objective.adaptive_sigma_w``, ``data.imbalance_tasks`` authors, ``data.action_noise``
    impulse_element, ``data.action_noise_draw`` per_batch, the per-suite α of :func:`paper_small`):
    docs/protocol.md lists them.
    """

    # data
    suite: str = "spatial"
    """The task suite trained on and evaluated (envs.SUITES)."""
    demos_per_task: int = 50
    """Expert demonstrations per task in the dataset, built under the cache directory on first use."""
    image_size: int = 128
    """Camera image size in pixels (an external dataset's images are resized to it)."""
    dataset_dir: str | None = None
    """Read the dataset from this directory instead of building it (None: build it under the cache directory)."""
    dataset_layout: str = "mee_jax"
    """The keys of the dataset in dataset_dir: mee_jax (ours), libero or bridge (those releases), or a JSON
    file of keys (mee_jax.data.layout)."""
    data_source: str = "memory"
    """memory: hold every episode in RAM; array_record: gather the frames each batch needs from a memory-mapped
    step copy of the dataset's array_record files, built on first use (datasets larger than memory; the same
    batches; mee_jax.data.disk_store)."""
    data_cache_episodes: int = 32
    """With data_source array_record and image noise: how many episodes' corrupted frames to keep in memory; a
    batch touching more corrupts them again."""
    data: DataRegime = dataclasses.field(default_factory=DataRegime)
    """The regime of the training split (few-shot, imbalance, image and action noise)."""
    validation_fraction: float = 0.1
    """The last fraction of each task's demonstrations, held out when the dataset is built."""
    # policy
    policy: str = "bc_transformer"
    """The policy (mee_jax.models)."""
    model_preset: str = "paper"
    """The policy's sizes (one of the policy's presets)."""
    observation: str = "rgb"
    """What the policy sees besides proprioception and the instruction (mee_jax.batch): rgb, the cameras;
    low_dim, the object poses (trains on the suite's camera-less dataset and evaluates without rendering);
    rgb_low_dim, both."""
    action_chunk: int | None = None
    """A regression policy's chunk length K in place of its preset's (1: the single-step BC-RNN /
    BC-Transformer of LIBERO's baselines, executed with replan_steps 1; None: the preset's)."""
    denoiser_depth: int | None = None
    """The number of DiT blocks of a generative head (12: the paper's BC-DP; the paper preset has 8; None: the
    preset's)."""
    # objective
    objective: Objective = dataclasses.field(default_factory=Objective)
    """The training objective: the base loss (MSE) + alpha·MEE after warmup_fraction of the steps."""
    # optimisation
    batch_size: int = 128
    """Windows per step (global, split over all local devices)."""
    epochs: int = 50
    """Epochs over the dataset (unless steps is set)."""
    steps: int | None = None
    """Train this many steps (none: train for epochs epochs)."""
    learning_rate: float = 1e-4
    """AdamW's learning rate."""
    b1: float = 0.9
    """AdamW's β1."""
    b2: float = 0.999
    """AdamW's β2."""
    weight_decay: float = 1e-4
    """AdamW's weight decay."""
    grad_clip: float = 0.0
    """Clip the gradient to this global norm (0: no clipping)."""
    ema_decay: float = 0.0
    """> 0: also keep an exponential moving average of the parameters with this decay
    (mee_jax.training.step.update_ema), which validation and evaluation then use in place of the last step's
    parameters (eval.py --params raw runs those)."""
    # recipe options (augmentation, schedule, chunk execution), all off by default
    augment_shift: int = 0
    """Pad the camera images by this many pixels and crop them back at a random offset per window
    (mee_jax.training.augment.random_shift)."""
    color_jitter: float = 0.0
    """Scale brightness, contrast and saturation by random factors in [1 - it, 1 + it], drawn per window
    (mee_jax.training.augment.color_jitter)."""
    lr_schedule: str = "constant"
    """The learning rate after the warm-up: constant, or cosine decaying to 0 at the last step
    (mee_jax.training.step.learning_rate_schedule)."""
    warmup_steps: int = 0
    """Ramp the learning rate linearly from 0 to learning_rate over this many steps."""
    binarize_gripper: bool = False
    """Execute the sign of the predicted gripper command at evaluation (as LIBERO's policies do)."""
    replan_steps: int = 1
    """Execute this many actions of each predicted chunk open loop before predicting the next."""
    temporal_ensemble: float = 0.0
    """Average every chunk's prediction for the current step with ACT's weights exp(-m·i), i = 0 for the
    oldest, m = this value (0: off; needs replan_steps 1)."""
    adaptive_ensemble: int = 0
    """h > 0: average the predictions for the current step of the last h chunks with SimplerEnv's adaptive
    weights exp(adaptive_alpha · cosine to the newest) (SimplerEnv: h = 7; needs replan_steps 1 and no
    temporal_ensemble)."""
    adaptive_alpha: float = 0.1
    """The α of adaptive_ensemble's weights (SimplerEnv: 0.1)."""
    seed: int = 0
    """The seed of the policy's initialisation and of the batch order (the regime's draws use data.seed)."""
    # bookkeeping
    log_every: int = 50
    """Log the training metrics and the error entropy every this many steps."""
    validate_every: int = 500
    """Compare the policy's action chunks with the expert's on held-out windows every this many steps
    (val_mse, per dimension; 0: never)."""
    validation_windows: int = 1024
    """The held-out windows of a validation (at most)."""
    checkpoint_every: int = 1000
    """Save a checkpoint every this many steps."""
    keep_checkpoints: int = 3
    """The checkpoints kept (the last ones)."""
    # evaluation after training
    eval_trials: int = 50
    """Initial states per task of the evaluation after training (0: none)."""
    physics: str | None = None
    """The engine of that evaluation and of the expert dataset's build, mjx or c (envs.physics; none: MuJoCo C
    on a CPU, MJX on an accelerator); the reports and the dataset's metadata record the engine that ran."""

    def __post_init__(self):
        """Refuses any field out of its range, before anything is built or written (every message names the
        field and the value): a NaN learning rate or bandwidth would otherwise train to NaN parameters. The
        nested configs have checked their own fields when they were made."""
        for group, kind in NESTED_CONFIGS.items():
            if not isinstance(getattr(self, group), kind):
                raise TypeError(f"{group} must be a {kind.__name__}, got {getattr(self, group)!r}")
        _check_choice("suite", self.suite, SUITES)
        _check_choice("policy", self.policy, POLICY_NAMES)
        _check_choice("model_preset", self.model_preset, PRESET_NAMES)
        if self.model_preset not in presets_of(self.policy):
            raise ValueError(f"model_preset {self.model_preset!r} is not a preset of policy {self.policy!r}; its "
                             f"presets are {', '.join(presets_of(self.policy))}")
        _check_choice("observation", self.observation, OBSERVATION_MODES)
        _check_choice("lr_schedule", self.lr_schedule, LR_SCHEDULES)
        if self.physics is not None:
            _check_choice("physics", self.physics, PHYSICS)
        for name in ("demos_per_task", "batch_size", "epochs", "log_every", "checkpoint_every", "keep_checkpoints",
                     "validation_windows", "replan_steps"):
            _check_at_least(name, getattr(self, name), 1)
        for name in ("augment_shift", "warmup_steps", "validate_every", "eval_trials", "adaptive_ensemble"):
            _check_at_least(name, getattr(self, name), 0)
        _check_at_least("image_size", self.image_size, 8)
        check_layout_name(self.dataset_layout)
        _check_choice("data_source", self.data_source, DATA_SOURCES)
        _check_at_least("data_cache_episodes", self.data_cache_episodes, 1)
        if self.dataset_layout != "mee_jax" and self.dataset_dir is None:
            raise ValueError(f"dataset_layout {self.dataset_layout!r} is for an external dataset: pass its "
                             "--dataset-dir (the expert datasets built here have the mee_jax layout)")
        self._check_model_overrides()
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps} (leave it unset, or pass --steps none, to train "
                             f"for `epochs` epochs)")
        _check_number("learning_rate", self.learning_rate, low=0.0, low_open=True)
        _check_number("b1", self.b1, low=0.0, high=1.0)
        _check_number("b2", self.b2, low=0.0, high=1.0)
        for name in ("weight_decay", "grad_clip", "color_jitter", "temporal_ensemble", "adaptive_alpha"):
            _check_number(name, getattr(self, name), low=0.0)
        _check_number("validation_fraction", self.validation_fraction, low=0.0, high=1.0)
        _check_number("ema_decay", self.ema_decay, low=0.0, high=1.0)
        if self.temporal_ensemble > 0 and self.replan_steps != 1:
            raise ValueError(
                f"temporal_ensemble {self.temporal_ensemble} needs replan_steps 1 (it ensembles a prediction "
                f"made at every step), got replan_steps {self.replan_steps}"
            )
        self._check_execution_fits_the_chunk()
        self._check_image_options()
        if self.steps is not None and self.warmup_steps >= self.steps:
            raise ValueError(f"warmup_steps {self.warmup_steps} must be < steps {self.steps}: the learning rate "
                             f"would ramp up for the whole run")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed < SEED_LIMIT:
            raise ValueError(f"seed must be an integer in [0, 2**32), got {self.seed!r}")

    def _check_execution_fits_the_chunk(self) -> None:
        """``replan_steps`` ≤ the policy's chunk length K, checked here and not first by the evaluation after
        training (which refuses a run executed past its chunks)."""
        chunk = make_policy(self.policy, self.model_preset, **self.model_overrides()).config.chunk
        if self.replan_steps > chunk:
            fix = (f"pass --replan-steps {chunk}" if self.policy not in REGRESSION_POLICIES
                   else f"pass --replan-steps {chunk}, or --action-chunk {self.replan_steps} or more")
            raise ValueError(f"replan_steps {self.replan_steps} exceeds the chunk length K={chunk} of policy "
                             f"{self.policy!r} at model_preset {self.model_preset!r} ({fix})")

    def _check_image_options(self) -> None:
        """Refuses image options on a run without camera images, where they would silently do nothing."""
        if "rgb" in self.observation:
            return
        given = {"augment_shift": self.augment_shift, "color_jitter": self.color_jitter,
                 "data.image_noise": self.data.image_noise}
        given = {name: value for name, value in given.items() if value not in (0, 0.0, None)}
        if given:
            options = ", ".join(f"{name} {value!r}" for name, value in given.items())
            raise ValueError(f"{options}: image option(s), but observation {self.observation!r} has no camera "
                             "images (use observation rgb or rgb_low_dim, or leave them unset)")
        if self.adaptive_ensemble and (self.replan_steps != 1 or self.temporal_ensemble > 0):
            raise ValueError(f"adaptive_ensemble {self.adaptive_ensemble} needs replan_steps 1 and temporal_ensemble 0, "
                             f"got {self.replan_steps} and {self.temporal_ensemble}")

    def model_overrides(self) -> dict[str, int]:
        """The policy config fields this run sets over its ``model_preset`` (``make_policy``'s overrides)."""
        overrides = {"chunk": self.action_chunk, "denoiser_depth": self.denoiser_depth}
        return {name: value for name, value in overrides.items() if value is not None}

    def _check_model_overrides(self) -> None:
        if self.action_chunk is not None:
            _check_at_least("action_chunk", self.action_chunk, 1)
            if self.policy not in REGRESSION_POLICIES:
                raise ValueError(f"action_chunk is for the regression policies {', '.join(REGRESSION_POLICIES)}; "
                                 f"policy {self.policy!r} keeps its preset's chunk (its head_steps depend on it)")
            if self.replan_steps > self.action_chunk:
                raise ValueError(f"replan_steps {self.replan_steps} exceeds action_chunk {self.action_chunk}: a "
                                 f"chunk of {self.action_chunk} step(s) cannot be executed for longer (pass "
                                 f"--replan-steps {self.action_chunk})")
        if self.denoiser_depth is not None:
            _check_at_least("denoiser_depth", self.denoiser_depth, 1)
            if self.policy not in GENERATIVE_POLICIES:
                raise ValueError(f"denoiser_depth is for the generative policies {', '.join(GENERATIVE_POLICIES)}; "
                                 f"policy {self.policy!r} has no denoiser")

    def override(self, changes: Mapping[str, Any]) -> TrainConfig:
        """This config with ``changes`` by dotted field name: ``{"objective.alpha": 0.5, "steps": 6}``.

        The train.py flags, the study's ``--set`` keys and tests name fields this way; code that knows the field
        may as well use ``dataclasses.replace`` (with a nested ``replace`` for a nested config). All changes are
        made in one construction, so that fields checked together (``objective.loss`` and
        ``objective.adaptive_sigma_w``) may change together. A whole nested config (``"objective"``) is applied
        before the changes of its fields. Raises ValueError naming an unknown name and the close matches.
        """
        for name in changes:
            check_field_name(name)
        top = {name: value for name, value in changes.items() if "." not in name}
        nested: dict[str, dict[str, Any]] = {}
        for name, value in changes.items():
            if "." in name:
                group, field = name.split(".", 1)
                nested.setdefault(group, {})[field] = value
        for group, fields in nested.items():
            try:
                top[group] = dataclasses.replace(top.get(group, getattr(self, group)), **fields)
            except ValueError as error:  # the nested config names its own field: say whose
                raise ValueError(f"{group}: {error}") from None
        return dataclasses.replace(self, **top)

    def flat(self) -> dict[str, Any]:
        """Every field by its dotted name (:func:`field_names`), the nested configs' fields in their place."""
        return {name: _field_value(self, name) for name in field_names()}

    def differences(self, other: TrainConfig) -> dict[str, tuple[Any, Any]]:
        """``{dotted name: (this value, other's)}`` of the fields where the two differ."""
        theirs = other.flat()
        return {name: (value, theirs[name]) for name, value in self.flat().items() if value != theirs[name]}

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON values, the nested configs as dicts of theirs (``config.json``'s layout)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], source: str = "config") -> TrainConfig:
        """The config of :meth:`to_dict`'s nested layout, or of the flat layout (:data:`FLAT_LAYOUT_NAMES` at the
        top level). Fields a file lacks take their defaults; an unknown key is refused, naming ``source``."""
        changes: dict[str, Any] = {}
        for key, value in values.items():
            if key in NESTED_CONFIGS and isinstance(value, Mapping):
                changes.update({f"{key}.{field}": nested for field, nested in value.items()})
            else:
                changes[FLAT_LAYOUT_NAMES.get(key, key)] = value
        unknown = [name for name in changes if name not in _known_names()]
        if unknown:
            raise ValueError(f"{source}: unknown config keys {sorted(unknown)}")
        return cls().override(changes)

    def save(self, path: str | pathlib.Path) -> None:
        pathlib.Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | pathlib.Path) -> TrainConfig:
        return cls.from_dict(json.loads(pathlib.Path(path).read_text()), source=str(path))


@functools.cache
def field_names() -> tuple[str, ...]:
    """The dotted name of every field of :class:`TrainConfig` in declaration order, a nested config's fields
    (``objective.alpha``) where the config is declared."""
    names: list[str] = []
    for field in dataclasses.fields(TrainConfig):
        if field.name in NESTED_CONFIGS:
            names += [f"{field.name}.{nested.name}" for nested in dataclasses.fields(NESTED_CONFIGS[field.name])]
        else:
            names.append(field.name)
    return tuple(names)


@functools.cache
def _known_names() -> frozenset[str]:
    """The names :meth:`TrainConfig.override` takes: the dotted fields and the nested configs as a whole."""
    return frozenset(field_names()) | frozenset(NESTED_CONFIGS)


def close_names(name: str) -> list[str]:
    """The dotted field names ``name`` may have meant: those ending in the same field name (``alpha`` ->
    ``objective.alpha``, ``adaptive_alpha``), then the similar spellings."""
    last = name.rsplit(".", 1)[-1]
    same_field = [known for known in field_names() if known.rsplit(".", 1)[-1] == last]
    similar = difflib.get_close_matches(name, field_names(), n=3)
    return list(dict.fromkeys(same_field + similar))


def check_field_name(name: str) -> None:
    """Refuses a name that is not a field of :class:`TrainConfig` (dotted for a nested one), with its close
    matches."""
    if name not in _known_names():
        matches = close_names(name)
        hint = f"; did you mean {' or '.join(matches)}?" if matches else ""
        raise ValueError(f"unknown config field {name!r}{hint}")


def _field_value(config: TrainConfig, name: str) -> Any:
    """The value of a dotted field name: ``objective.alpha`` is ``config.objective.alpha``."""
    value: Any = config
    for part in name.split("."):
        value = getattr(value, part)
    return value


# The flat layout of config.json (every field at the top level): a nested field's own name, except
# DataRegime.seed, which is data_seed there. Flat name -> dotted name.
FLAT_LAYOUT_NAMES: dict[str, str] = {
    ("data_seed" if group == "data" and field.name == "seed" else field.name): f"{group}.{field.name}"
    for group, kind in NESTED_CONFIGS.items()
    for field in dataclasses.fields(kind)
}


# jax.random.key takes a seed that fits 32 bits without x64 (2**70 was an OverflowError after the run directory
# was made).
SEED_LIMIT = 2**32


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}")


def _check_at_least(name: str, value: int, low: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def _check_number(name: str, value: float, *, low: float, high: float | None = None, low_open: bool = False) -> None:
    """Refuses a value that is not a finite number in [low, high) (or (low, high) with ``low_open``)."""
    in_range = (
        isinstance(value, (int, float))
        and math.isfinite(value)
        and (value > low if low_open else value >= low)
        and (high is None or value < high)
    )
    if not in_range:
        bounds = f"{'(' if low_open else '['}{low:g}, {'inf' if high is None else f'{high:g}'})"
        raise ValueError(f"{name} must be a finite number in {bounds}, got {value!r}")



def demo() -> TrainConfig:
    """CPU, minutes: the low-dimensional Spatial dataset (no cameras: object poses + proprioception), a tiny
    BC-Transformer, T-MEE from one third of training; gripper binarised, chunks replanned every 2 steps.

    100 demos per task (90 trained on): with 50, the held-out yaw error over-fits after ~5k steps; replanning
    every 2 steps beats closed-loop execution (28% -> 55% on seed-1 states) and 4 (48%). No parameter average:
    --ema-decay 0.999 raised success by 13.7 points over 20 runs of 6,000 steps, but not at this preset's 10,000
    (-4.4 points over 5 runs); docs/results.md.
    """
    return TrainConfig(
        suite="spatial",
        demos_per_task=100,
        image_size=32,
        observation="low_dim",
        model_preset="tiny",
        objective=Objective(alpha=0.1),
        batch_size=64,
        epochs=1,
        steps=10000,
        learning_rate=1e-3,
        weight_decay=1e-4,
        grad_clip=1.0,
        binarize_gripper=True,
        replan_steps=2,
        log_every=100,
        validate_every=1000,
        checkpoint_every=2000,
        eval_trials=5,
    )


def demo_rgb() -> TrainConfig:
    """CPU, under an hour: the demo's recipe from pixels (both 32-px cameras + proprioception, no object state),
    50 demos per task, random-shift augmentation.

    Measured (bench/results/learning_cpu.md): success on the fixed states rises from 8% at 5k steps to 48%
    (24/50) at 20k; checkpoints every 2,500 steps are kept for ``python -m mee_jax.evaluation.curve``.
    """
    return dataclasses.replace(demo(), demos_per_task=50, observation="rgb", batch_size=32, steps=20000,
                               augment_shift=2, checkpoint_every=2500, keep_checkpoints=8)


def demo_bridge() -> TrainConfig:
    """CPU, minutes: the demo's recipe on the Bridge suite (low-dim), its dataset's long-tailed mix of the four
    evaluated and three distractor tasks (200 demos of the most frequent task, 760 in all; docs/bridge.md),
    20,000 steps, evaluated on each task's 24 grid episodes."""
    return dataclasses.replace(demo(), suite="bridge", demos_per_task=200, steps=20000, eval_trials=24)


def vla_demo() -> TrainConfig:
    """The VLA families on the demo's data with the paper's large-model setting: MEE weight 1e-2 from a third of
    training (the authors' VLA-TMEE), chunk 8 (the families' presets), the tiny presets. Pick the family with
    --policy (vla_gr00t, vla_pi0, vla_oft, vla_dual); OFT's LIBERO setting executes the chunk open loop:
    --replan-steps 8."""
    config = demo()
    return dataclasses.replace(config, policy="vla_gr00t", objective=dataclasses.replace(config.objective, alpha=0.01))


# The appendix's MEE weight α per suite for BC-RNN and BC-Transformer (the one for BC-DP differs).
PAPER_SMALL_ALPHA: dict[str, float] = {"spatial": 1.0, "goal": 1.0, "long": 1.0, "object": 0.1}
# α per policy and suite of the appendix's small models; a policy or suite not listed gets Spatial's α of
# BC-Transformer.
PAPER_SMALL_ALPHA_BY_POLICY: dict[str, dict[str, float]] = {
    "bc_rnn": PAPER_SMALL_ALPHA,
    "bc_transformer": PAPER_SMALL_ALPHA,
    "bc_diffusion": {"spatial": 0.01, "object": 0.01, "goal": 0.1, "long": 0.1},
}


def paper_small(suite: str = "spatial", policy: str = "bc_transformer", model_preset: str = "paper") -> TrainConfig:
    """The appendix's small-model protocol for ``policy`` on ``suite``: the class defaults (the paper's
    optimisation, 128-px cameras, 50 epochs), the gripper binarised, and the appendix's α for that suite and
    policy (:data:`PAPER_SMALL_ALPHA_BY_POLICY`). ``train.py --preset paper-small --suite S --policy P`` is
    ``paper_small(S, P)`` (``model_preset`` is a parameter so that a policy without a paper preset can be
    given its own)."""
    alpha = PAPER_SMALL_ALPHA_BY_POLICY.get(policy, {}).get(suite, PAPER_SMALL_ALPHA["spatial"])
    return TrainConfig(suite=suite, policy=policy, model_preset=model_preset, objective=Objective(alpha=alpha),
                       binarize_gripper=True)


# The presets of ``train.py --preset NAME``. A factory's parameters are fields of TrainConfig: the flags of
# those names are passed to it (:func:`preset`).
PRESET_FACTORIES: dict[str, Callable[..., TrainConfig]] = {
    "paper-small": paper_small,
    "demo": demo,
    "demo-rgb": demo_rgb,
    "demo-bridge": demo_bridge,
    "vla-demo": vla_demo,
}
# Each preset's config with its factory's defaults.
PRESETS: dict[str, TrainConfig] = {name: factory() for name, factory in PRESET_FACTORIES.items()}


def preset(name: str, changes: Mapping[str, Any] | None = None) -> TrainConfig:
    """The preset ``name`` with ``changes`` (dotted names, :meth:`TrainConfig.override`), as train.py builds it:
    the changes named like the factory's parameters are passed to it (``--preset paper-small --suite object``
    gets ``paper_small("object")``'s α), then all changes override its config (an explicit ``objective.alpha``
    wins)."""
    if name not in PRESET_FACTORIES:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(sorted(PRESET_FACTORIES))}")
    changes = dict(changes or {})
    factory = PRESET_FACTORIES[name]
    arguments = {key: changes[key] for key in inspect.signature(factory).parameters if key in changes}
    return factory(**arguments).override(changes)


def _owner(name: str) -> tuple[type, str]:
    """(the dataclass declaring a dotted field, the field's own name)."""
    group, _, field = name.rpartition(".")
    return (NESTED_CONFIGS[group] if group else TrainConfig), field


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass's fields (the string after a field's line), whitespace folded."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for node, following in itertools.pairwise(body):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant) and isinstance(following.value.value, str)):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def _flag_type(name: str) -> tuple[type, bool]:
    """(base type, optional?) of a field annotation such as ``int | None`` (``str`` for a ``Literal`` of names)."""
    owner, field = _owner(name)
    hint = typing.get_type_hints(owner)[field]
    args = typing.get_args(hint)
    optional = isinstance(hint, types.UnionType) and type(None) in args
    if optional:
        hint = next(a for a in args if a is not type(None))
    if typing.get_origin(hint) is typing.Literal:
        hint = type(typing.get_args(hint)[0])
    return hint, optional


def flag_choices() -> dict[str, tuple[str, ...]]:
    """The fields that take one of a few names, by dotted name (``--help`` lists them; a typo fails at
    parsing). The tuples are the ones the configs check their values against."""
    return {
        "suite": SUITES,
        "data_source": DATA_SOURCES,
        "data.imbalance_tasks": IMBALANCE_TASKS,
        "data.image_noise": tuple(IMAGE_NOISES),
        "data.action_noise": tuple(ACTION_NOISES),
        "data.action_noise_draw": tuple(ACTION_NOISE_DRAWS),
        "policy": POLICY_NAMES,
        "model_preset": PRESET_NAMES,
        "observation": OBSERVATION_MODES,
        "objective.loss": OBJECTIVE_LOSSES,
        "objective.granularity": GRANULARITIES,
        "objective.base_loss": BASE_LOSSES,
        "lr_schedule": LR_SCHEDULES,
        "physics": PHYSICS,
    }


_BOOLEANS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def flag_name(name: str) -> str:
    """The flag of a dotted field name: ``--objective.sigma-w``, ``--batch-size``."""
    return "--" + name.replace("_", "-")


def parse_flag(name: str, text: str) -> Any:
    """``text`` as the value of the field ``name`` (dotted), as train.py parses its flag: ``none`` for None
    where the field may be None, true/false (1/0, yes/no) for a boolean, one of :func:`flag_choices`. The study's
    tokens and ``--set`` use it, so that a field's type is declared once. Raises ValueError naming the flag."""
    check_field_name(name)
    if name in NESTED_CONFIGS:
        raise ValueError(f"{name} is a config of its own: set its fields ({name}.FIELD)")
    base, optional = _flag_type(name)
    if optional and text.lower() in ("none", ""):
        return None
    if base is bool:  # bool("False") is True: booleans are spelled out
        if text.lower() not in _BOOLEANS:
            raise ValueError(f"{flag_name(name)}: expected true/false (1/0, yes/no), got {text!r}")
        return _BOOLEANS[text.lower()]
    try:
        value = base(text)
    except ValueError:
        raise ValueError(f"{flag_name(name)}: expected {base.__name__}, got {text!r}") from None
    choices = flag_choices().get(name)
    if choices and value not in choices:
        raise ValueError(f"{flag_name(name)}: {value!r} is not one of {', '.join(choices)}")
    return value


def _argument_type(name: str) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            return parse_flag(name, text)
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error).removeprefix(flag_name(name) + ": ")) from None

    parse.__name__ = _owner(name)[1]  # argparse's "invalid <name> value" when a message is missing
    return parse


def _metavar(name: str) -> str:
    """``{a,b}`` for names, ``{true,false}``, else the type; ``|none`` where the field may be None."""
    base, optional = _flag_type(name)
    choices = flag_choices().get(name)
    if choices:
        shown = "{" + ",".join(choices) + "}"
    else:
        shown = "{true,false}" if base is bool else base.__name__.upper()
    return shown + ("|none" if optional else "")


def _help(name: str) -> str:
    """The field's docstring as plain text and the demo preset's value (argparse's ``%`` escaped)."""
    owner, field = _owner(name)
    text = field_docs(owner).get(field, "")
    text = re.sub(r":\w+:`~?([^`]+)`", r"\1", text).replace("``", "")  # reST roles and literals, as plain text
    value = _field_value(PRESETS["demo"], name)
    shown = ("none" if value is None else str(value).lower() if isinstance(value, bool)
             else f"{value:g}" if isinstance(value, float) else value)
    return f"{text} [demo: {shown}]".replace("%", "%%")


def _add_config_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per field of TrainConfig, in a group per config (its fields in declaration order)."""
    titles = {"": "TrainConfig (over the preset's values)", "data": "data: the regime of the training split "
              "(mee_jax.data.regimes.DataRegime)", "objective": "objective: the training objective (mee_jax.Objective)"}
    groups = {group: parser.add_argument_group(title) for group, title in titles.items()}
    for name in field_names():
        group = name.rpartition(".")[0]
        groups[group].add_argument(flag_name(name), dest=name, type=_argument_type(name),
                                   default=argparse.SUPPRESS, metavar=_metavar(name), help=_help(name))


def build_parser() -> argparse.ArgumentParser:
    """train.py's parser: its own flags (``--preset``, ``--workdir``, ...) and one per config field."""
    parser = argparse.ArgumentParser(
        description="Train a policy with MSE + MEE and evaluate it. Every field of TrainConfig is a flag: "
                    "--field-name VALUE for a top-level field, --objective.field-name and --data.field-name for "
                    "those of the nested configs (none: None, true/false: booleans).",
        usage="%(prog)s [--preset NAME] [--workdir DIR] [--resume] [--FIELD VALUE ...]")
    run = parser.add_argument_group("the run")
    run.add_argument("--preset", choices=sorted(PRESET_FACTORIES), default="demo",
                     help="the config the field flags override (default demo; paper-small takes its α from "
                          "--suite and --policy)")
    run.add_argument("--workdir", default=None, metavar="DIR", help="run directory (default: under the cache directory)")
    run.add_argument("--resume", action="store_true", help="continue the run in --workdir from its last checkpoint")
    run.add_argument("--distributed", action="store_true", help="multi-host: call jax.distributed.initialize()")
    watchdog.add_timeout_flag(run)
    run.add_argument("--population-seeds", type=_seed_list, default=None, metavar="SEEDS",
                     help="train one run per seed (e.g. 0-15 or 0,2,5-7) as one population, one compiled "
                          "program (mee_jax.training.population); members go to WORKDIR/memberNN_seedS")
    _add_config_flags(parser)
    return parser


def parse_args(argv: list[str] | None = None) -> tuple[TrainConfig, argparse.Namespace]:
    """The config of ``train.py``'s flags: ``--preset`` (default ``demo``, :func:`preset`) overridden by the
    field flags given. A bad value or an unknown flag exits (code 2) with one line naming it, before anything
    is built or written."""
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        parser.error(_unrecognized(unknown))
    changes = {name: getattr(args, name) for name in field_names() if hasattr(args, name)}
    try:
        return preset(args.preset, changes), args
    except ValueError as error:  # a value out of range: one line naming it
        parser.error(str(error))


def _unrecognized(words: list[str]) -> str:
    """argparse's message for unknown arguments, with the flags the first unknown flag may have meant."""
    message = f"unrecognized arguments: {' '.join(words)}"
    flag = next((word for word in words if word.startswith("--")), None)
    if flag is not None:
        matches = close_names(flag[2:].split("=", 1)[0].replace("-", "_"))
        if matches:
            message += f" (did you mean {' or '.join(flag_name(match) for match in matches)}?)"
    return message


def parse_seed_list(text: str) -> tuple[int, ...]:
    """``"0-3,7"`` -> (0, 1, 2, 3, 7): comma-separated seeds and inclusive ranges, each seed once."""
    seeds: list[int] = []
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            low, high = int(first), int(last if dash else first)
        except ValueError:
            raise ValueError(f"seeds {text!r}: {part!r} is not a seed or a range such as 0-15") from None
        if high < low:
            raise ValueError(f"seeds {text!r}: the range {part!r} is empty")
        seeds += range(low, high + 1)
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {text!r}: a seed is listed twice")
    return tuple(seeds)


def _seed_list(text: str) -> tuple[int, ...]:
    try:
        return parse_seed_list(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
