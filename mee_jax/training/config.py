"""The one typed config of a training run, its presets, and the command line built from it.

Every field of :class:`TrainConfig` is a flag of ``train.py`` (``--field-name value``); ``--preset`` picks the
defaults the flags override. Two fields are configs of their own, declared once where they are used: ``data``
(:class:`~mee_jax.data.regimes.DataRegime`, the regime of the training split) and ``objective``
(:class:`~mee_jax.losses.Objective`). Their fields keep flat names, :data:`NESTED_FLAGS` (``--sigma``,
``--few-shot-fraction``, ``--data-seed`` for ``DataRegime.seed``): the flags, the study's ``--set`` keys, keyword
arguments of ``TrainConfig(...)`` and ``dataclasses.replace`` (``replace(config, sigma=0.25)`` replaces
``config.objective.sigma``) and attributes (``config.sigma``) all use them.

The resolved config is written as ``config.json`` next to the run's checkpoints (nested like the dataclasses),
and :meth:`TrainConfig.from_dict` reads it back (eval.py does), as well as the flat layout of runs written
before the nesting.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import pathlib
import types
import typing
from typing import Any

from envs import SUITES
from envs.physics import PHYSICS
from mee_jax import watchdog
from mee_jax.batch import OBSERVATION_MODES
from mee_jax.data.disk_store import DATA_SOURCES
from mee_jax.data.layout import check_layout_name
from mee_jax.data.regimes import IMBALANCE_TASKS, DataRegime
from mee_jax.losses import GRANULARITIES, Objective
from mee_jax.models import (
    GENERATIVE_POLICIES,
    POLICY_NAMES,
    PRESET_NAMES,
    REGRESSION_POLICIES,
    make_policy,
    presets_of,
)

LR_SCHEDULES = ("constant", "cosine")

# The nested configs of a TrainConfig: field name -> type.
NESTED_CONFIGS: dict[str, type] = {"data": DataRegime, "objective": Objective}
# The flat name of a nested field where its own would be ambiguous at the top level.
_RENAMED = {("data", "seed"): "data_seed"}
# Flat name -> (nested config, its field), in declaration order: DataRegime's fields, then Objective's.
NESTED_FLAGS: dict[str, tuple[str, str]] = {
    _RENAMED.get((group, field.name), field.name): (group, field.name)
    for group, kind in NESTED_CONFIGS.items()
    for field in dataclasses.fields(kind)
}


def _nest(values: dict[str, Any]) -> dict[str, Any]:
    """``TrainConfig`` keyword arguments with flat names (``sigma=...``) folded into its nested configs: each
    replaces that field of the given nested config (``objective=...``), or of the default one."""
    values = dict(values)
    changes: dict[str, dict[str, Any]] = {}
    for name, (group, field) in NESTED_FLAGS.items():
        if name in values:
            changes.setdefault(group, {})[field] = values.pop(name)
    for group, fields in changes.items():
        values[group] = dataclasses.replace(values.get(group, NESTED_CONFIGS[group]()), **fields)
    return values


def _accepts_flat_names(cls: type) -> type:
    """Lets the dataclass's ``__init__`` (and so ``dataclasses.replace``) take :data:`NESTED_FLAGS` keywords."""
    generated = cls.__init__

    @functools.wraps(generated)
    def __init__(self, **values):
        generated(self, **_nest(values))

    cls.__init__ = __init__
    return cls


@_accepts_flat_names
@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """What to train, on what data, with which objective, for how long.

    Data: the dataset of ``suite`` with ``demos_per_task`` expert demonstrations per task at ``image_size``
    pixels, built under the cache directory on first use (or read from ``dataset_dir``, whose keys
    ``dataset_layout`` names: ``mee_jax``, ours; ``libero`` or ``bridge``, those releases, their images resized
    to ``image_size``; or a JSON file, see ``mee_jax.data.layout``), shaped by the regime ``data``
    (:class:`~mee_jax.data.regimes.DataRegime`: ``few_shot_fraction``, ``imbalance_minority_demos`` with
    ``imbalance_tasks``, ``image_noise``, ``action_noise`` with ``action_noise_draw``, its draws seeded by
    ``data_seed``) on its training split. ``observation`` (``rgb``, ``low_dim``, ``rgb_low_dim``; see
    ``mee_jax.batch``) is what the policy sees besides proprioception and the instruction; a ``low_dim`` run
    trains on the suite's camera-less dataset and evaluates without rendering. The last
    ``validation_fraction`` of each task's demos are held out when the dataset is built; every
    ``validate_every`` steps (0: never) the policy's action chunks on up to ``validation_windows`` held-out
    windows are compared with the expert's (``val_mse``, per dimension). ``data_source`` (``memory``,
    ``array_record``) is where batches come from: every episode held in RAM, or gathered frame by frame from a
    memory-mapped step copy of the dataset's ``array_record`` files (``mee_jax.data.disk_store``), for a
    dataset larger than memory, holding the low-dim steps and at most ``data_cache_episodes`` episodes' frames
    corrupted by the regime's image noise; both give the same batches.

    Policy: ``policy`` at ``model_preset``'s sizes. ``action_chunk`` replaces a regression policy's chunk length K
    (1: the single-step BC-RNN / BC-Transformer of LIBERO's baselines, executed with ``replan_steps`` 1);
    ``denoiser_depth`` the number of DiT blocks of a generative head (12: the paper's BC-DP; the ``paper`` preset
    has 8).

    Objective: ``objective`` (:class:`mee_jax.Objective`): ``loss`` ∈ {mse, tmee, cw_tmee, ew_tmee, variance}, MSE +
    ``alpha``·MEE after ``warmup_fraction`` of the steps, with bandwidths ``sigma``/``sigma_w``
    (``adaptive_sigma_w``: Cw-TMEE's σ_w = √(N/1000)) and error ``granularity``. The study's controls:
    ``base_loss`` (mse, l1, huber with ``huber_delta``) in place of MSE, and ``match_gradient_scale`` (MSE
    weighted after the switch by the gradient-norm ratio the MEE term would have given).

    The defaults follow the paper; where the authors' code differs, a field picks the authors' variant
    (``granularity`` chunk/window, ``adaptive_sigma_w``, ``imbalance_tasks`` authors, ``action_noise``
    impulse_element, ``action_noise_draw`` per_batch, the per-suite ``alpha`` of ``--preset paper-small``):
    docs/protocol.md lists them.

    Optimisation: AdamW (``learning_rate``, ``b1``, ``b2``, ``weight_decay``), ``batch_size`` windows per step
    (global, split over all local devices), ``epochs`` over the dataset (or ``steps`` if set),
    ``grad_clip`` on the global norm (0 disables it). ``ema_decay`` > 0 also keeps an exponential moving
    average of the parameters (:func:`mee_jax.training.step.update_ema`), which validation and evaluation
    then use in place of the last step's parameters (``eval.py --params raw`` runs those).

    Recipe options (all off by default):
    ``augment_shift`` pads the camera images by that many pixels and crops them back at a random offset per
    window (:func:`mee_jax.training.augment.random_shift`).
    ``color_jitter`` scales brightness, contrast and saturation by random factors in [1 - it, 1 + it], drawn
    per window (:func:`mee_jax.training.augment.color_jitter`).
    ``lr_schedule`` ∈ {constant, cosine} is the learning rate after the warm-up, cosine decaying to 0 at the
    last step (:func:`mee_jax.training.step.learning_rate_schedule`).
    ``warmup_steps`` ramps the learning rate linearly from 0 to ``learning_rate`` over that many steps.
    ``binarize_gripper`` executes the sign of the predicted gripper command at evaluation (as LIBERO's do).
    ``replan_steps`` executes that many actions of each predicted chunk open loop before predicting the next.
    ``temporal_ensemble`` averages every chunk's prediction for the current step with ACT's weights
    exp(-m·i), i = 0 for the oldest, m = this value (0 disables it; needs ``replan_steps`` = 1).

    Evaluation: ``eval_trials`` initial states per task after training. ``physics`` (``mjx``, ``c``; see
    ``envs.physics``) is the engine of that evaluation and of the expert dataset's build (None: MuJoCo C on a
    CPU, MJX on an accelerator); the reports and the dataset's metadata record the engine that ran.
    ``adaptive_ensemble`` h > 0 averages the predictions for the current step of the last h chunks with
    SimplerEnv's adaptive weights exp(``adaptive_alpha``·cosine to the newest) (SimplerEnv: h = 7, α = 0.1;
    needs ``replan_steps`` = 1 and no ``temporal_ensemble``).
    """

    # data
    suite: str = "spatial"
    demos_per_task: int = 50
    image_size: int = 128
    dataset_dir: str | None = None
    dataset_layout: str = "mee_jax"
    data_source: str = "memory"
    data_cache_episodes: int = 32
    data: DataRegime = dataclasses.field(default_factory=DataRegime)
    validation_fraction: float = 0.1
    # policy
    policy: str = "bc_transformer"
    model_preset: str = "paper"
    observation: str = "rgb"
    action_chunk: int | None = None
    denoiser_depth: int | None = None
    # objective
    objective: Objective = dataclasses.field(default_factory=Objective)
    # optimisation
    batch_size: int = 128
    epochs: int = 50
    steps: int | None = None
    learning_rate: float = 1e-4
    b1: float = 0.9
    b2: float = 0.999
    weight_decay: float = 1e-4
    grad_clip: float = 0.0
    ema_decay: float = 0.0
    # recipe options (augmentation, schedule, chunk execution)
    augment_shift: int = 0
    color_jitter: float = 0.0
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    binarize_gripper: bool = False
    replan_steps: int = 1
    temporal_ensemble: float = 0.0
    adaptive_ensemble: int = 0
    adaptive_alpha: float = 0.1
    seed: int = 0
    # bookkeeping
    log_every: int = 50
    validate_every: int = 500
    validation_windows: int = 1024
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    # evaluation after training (0 trials: none), and the physics engine of it and of the dataset's build
    # (envs.physics: mjx or c; None: c on a CPU, mjx on an accelerator)
    eval_trials: int = 50
    physics: str | None = None

    def __getattr__(self, name: str) -> Any:
        """A nested field by its flat name (:data:`NESTED_FLAGS`): ``config.sigma`` is ``config.objective.sigma``,
        ``config.data_seed`` is ``config.data.seed``. Only called for names that are not attributes."""
        if name not in NESTED_FLAGS:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        group, field = NESTED_FLAGS[name]
        return getattr(object.__getattribute__(self, group), field)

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
                 "image_noise": self.data.image_noise}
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

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON values, the nested configs as dicts of theirs (``config.json``'s layout)."""
        return dataclasses.asdict(self)

    def flags(self) -> dict[str, Any]:
        """Every field by its flag name, the nested ones flattened (the command line's view, and the layout of
        ``config.json`` before the nesting)."""
        return {name: getattr(getattr(self, group), field) if group else getattr(self, name)
                for name, group, field in _flags()}

    def differences(self, other: TrainConfig) -> dict[str, tuple[Any, Any]]:
        """``{flag name: (this value, other's)}`` of the fields where the two differ."""
        theirs = other.flags()
        return {name: (value, theirs[name]) for name, value in self.flags().items() if value != theirs[name]}

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "config") -> TrainConfig:
        """The config of :meth:`to_dict`'s nested layout, or of the flat one of runs written before the nesting
        (:data:`NESTED_FLAGS` at the top level). Fields a file lacks take their defaults."""
        known = {field.name for field in dataclasses.fields(cls)} | set(NESTED_FLAGS)
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"{source}: unknown config keys {unknown}")
        values = dict(values)
        for group, kind in NESTED_CONFIGS.items():
            if isinstance(values.get(group), dict):
                fields = values[group]
                unknown = sorted(set(fields) - {field.name for field in dataclasses.fields(kind)})
                if unknown:
                    raise ValueError(f"{source}: unknown {group} config keys {unknown}")
                values[group] = kind(**fields)
        return cls(**values)

    def save(self, path: str | pathlib.Path) -> None:
        pathlib.Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | pathlib.Path) -> TrainConfig:
        return cls.from_dict(json.loads(pathlib.Path(path).read_text()), source=str(path))


def _flags() -> list[tuple[str, str | None, str]]:
    """(flag name, nested config or None, field) of every flag, in declaration order: a nested config's fields
    where the config is declared."""
    flags = []
    for field in dataclasses.fields(TrainConfig):
        if field.name in NESTED_CONFIGS:
            flags += [(name, group, nested) for name, (group, nested) in NESTED_FLAGS.items() if group == field.name]
        else:
            flags.append((field.name, None, field.name))
    return flags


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


_DEMO = TrainConfig(
    suite="spatial",
    demos_per_task=100,
    image_size=32,
    observation="low_dim",
    model_preset="tiny",
    alpha=0.1,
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

# The appendix's MEE weight α per suite for BC-RNN and BC-Transformer (the one for BC-DP differs).
PAPER_SMALL_ALPHA: dict[str, float] = {"spatial": 1.0, "goal": 1.0, "long": 1.0, "object": 0.1}
# α per policy and suite of the appendix's small models; a policy not listed keeps the preset's α.
PAPER_SMALL_ALPHA_BY_POLICY: dict[str, dict[str, float]] = {
    "bc_rnn": PAPER_SMALL_ALPHA,
    "bc_transformer": PAPER_SMALL_ALPHA,
    "bc_diffusion": {"spatial": 0.01, "object": 0.01, "goal": 0.1, "long": 0.1},
}

# The VLA families on the demo's data with the paper's large-model setting: MEE weight 1e-2 from a third of
# training (the authors' VLA-TMEE), chunk 8 (the families' presets), the tiny presets; pick the family with
# --policy (vla_gr00t, vla_pi0, vla_oft, vla_dual). OFT's LIBERO setting executes the chunk open loop:
# --replan-steps 8.
_VLA_DEMO = dataclasses.replace(_DEMO, policy="vla_gr00t", alpha=0.01)

PRESETS: dict[str, TrainConfig] = {
    # The appendix's small-model protocol (BC-Transformer). Its α depends on the suite: parse_args takes it
    # from PAPER_SMALL_ALPHA_BY_POLICY unless --alpha is given; the preset itself holds Spatial's.
    "paper-small": TrainConfig(alpha=PAPER_SMALL_ALPHA["spatial"], binarize_gripper=True),
    # CPU, minutes: the low-dimensional Spatial dataset (no cameras: object poses + proprioception), a tiny
    # BC-Transformer, T-MEE from one third of training; gripper binarised, chunks replanned every 2 steps.
    # 100 demos per task (90 trained on): with 50, the held-out yaw error over-fits after ~5k steps; replanning
    # every 2 steps beats closed-loop execution (28% -> 55% on seed-1 states) and 4 (48%). No parameter average:
    # --ema-decay 0.999 raised success by 13.7 points over 20 runs of 6,000 steps, but not at this preset's
    # 10,000 (-4.4 points over 5 runs); docs/results.md.
    "demo": _DEMO,
    # CPU, under an hour: the same recipe from pixels (both 32-px cameras + proprioception, no object state),
    # 50 demos per task, random-shift augmentation. Measured (bench/results/learning_cpu.md): success on the fixed
    # states rises from 8% at 5k steps to 48% (24/50) at 20k; checkpoints every 2,500 steps are kept for
    # `python -m mee_jax.evaluation.curve`.
    "demo-rgb": dataclasses.replace(
        _DEMO,
        demos_per_task=50,
        observation="rgb",
        batch_size=32,
        steps=20000,
        augment_shift=2,
        checkpoint_every=2500,
        keep_checkpoints=8,
    ),
    "vla-demo": _VLA_DEMO,
}


def _flag_type(group: str | None, field: str) -> tuple[type, bool]:
    """(base type, optional?) of a field annotation such as ``int | None`` (``str`` for a ``Literal`` of names)."""
    hint = typing.get_type_hints(NESTED_CONFIGS[group] if group else TrainConfig)[field]
    args = typing.get_args(hint)
    optional = isinstance(hint, types.UnionType) and type(None) in args
    if optional:
        hint = next(a for a in args if a is not type(None))
    if typing.get_origin(hint) is typing.Literal:
        hint = type(typing.get_args(hint)[0])
    return hint, optional


_BOOLEANS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def _parse_value(base: type, optional: bool, name: str):
    def parse(text: str):
        if optional and text.lower() in ("none", ""):
            return None
        if base is bool:  # bool("False") is True: booleans are spelled out
            if text.lower() not in _BOOLEANS:
                raise argparse.ArgumentTypeError(f"--{name}: expected true/false (1/0, yes/no), got {text!r}")
            return _BOOLEANS[text.lower()]
        try:
            return base(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"--{name}: expected {base.__name__}, got {text!r}") from None

    return parse


def parse_flag(name: str, text: str) -> Any:
    """``text`` as the value of ``--name`` (a flat field name, :func:`parse_args`'s parser and choices): what
    the study's tokens use, so that a field's type is declared once. Raises ValueError naming the flag."""
    flags = {flag: (group, field) for flag, group, field in _flags()}
    if name not in flags:
        raise ValueError(f"unknown flag --{name}")
    try:
        value = _parse_value(*_flag_type(*flags[name]), name)(text)
    except argparse.ArgumentTypeError as error:
        raise ValueError(str(error)) from None
    choices = _flag_choices().get(name)
    if choices is not None and value is not None and value not in choices:
        raise ValueError(f"--{name}: {value!r} is not one of {', '.join(choices)}")
    return value


# Help lines of ``train.py --help`` (the other flags are described in ``TrainConfig``'s docstring).
FLAG_HELP = {
    "data_source": "memory: hold every episode in RAM (default); array_record: gather the frames each batch "
                   "needs from a step copy of the dataset's array_record files, built on first use (datasets "
                   "larger than memory; same batches). One of: memory, array_record",
    "data_cache_episodes": "with --data-source array_record and image noise: how many episodes' corrupted "
                           "frames to keep in memory (default 32); a batch touching more corrupts them again",
}


def parse_args(argv: list[str] | None = None) -> tuple[TrainConfig, argparse.Namespace]:
    """The config of ``train.py``'s flags: ``--preset`` (default ``demo``) overridden by ``--field value``."""
    parser = argparse.ArgumentParser(description="Train a policy with MSE + MEE and evaluate it.")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="demo")
    parser.add_argument("--workdir", default=None, help="run directory (default: under the cache directory)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --workdir from its last checkpoint")
    parser.add_argument("--distributed", action="store_true", help="multi-host: call jax.distributed.initialize()")
    watchdog.add_timeout_flag(parser)
    parser.add_argument("--population-seeds", type=_seed_list, default=None, metavar="SEEDS",
                        help="train one run per seed (e.g. 0-15 or 0,2,5-7) as one population, one compiled "
                             "program (mee_jax.training.population); members go to WORKDIR/memberNN_seedS")
    choices = _flag_choices()
    names = []
    for name, group, field in _flags():
        base, optional = _flag_type(group, field)
        parser.add_argument("--" + name.replace("_", "-"), dest=name, type=_parse_value(base, optional, name),
                            default=argparse.SUPPRESS, choices=choices.get(name), metavar=name.upper(),
                            help=FLAG_HELP.get(name))
        names.append(name)
    args = parser.parse_args(argv)
    # Only the flags given (``--steps none`` sets None: train for ``epochs`` epochs), by their flat names.
    overrides = {name: getattr(args, name) for name in names if hasattr(args, name)}
    if args.preset == "paper-small" and "alpha" not in overrides:
        overrides.update(_paper_small_alpha(PRESETS[args.preset], overrides))
    try:
        return dataclasses.replace(PRESETS[args.preset], **overrides), args
    except ValueError as error:  # a value out of range: one line naming it, and nothing written yet
        parser.error(str(error))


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


def _paper_small_alpha(preset: TrainConfig, overrides: dict[str, Any]) -> dict[str, float]:
    """``{"alpha": α}`` of the appendix for the run's policy and suite (the flags', else the preset's), or
    ``{}`` for a policy the appendix gives no α of."""
    policy = overrides.get("policy", preset.policy)
    suite = overrides.get("suite", preset.suite)
    table = PAPER_SMALL_ALPHA_BY_POLICY.get(policy, {})
    return {"alpha": table[suite]} if suite in table else {}


def _flag_choices() -> dict[str, tuple[str, ...]]:
    """The flags that take one of a few names (so that ``--help`` lists them and a typo fails at parsing)."""
    from mee_jax.data.noise import ACTION_NOISE_DRAWS, ACTION_NOISES, IMAGE_NOISES
    from mee_jax.losses import BASE_LOSSES, OBJECTIVE_LOSSES

    return {
        "suite": SUITES,
        "policy": POLICY_NAMES,
        "model_preset": PRESET_NAMES,
        "observation": OBSERVATION_MODES,
        "loss": OBJECTIVE_LOSSES,
        "base_loss": BASE_LOSSES,
        "granularity": GRANULARITIES,
        "imbalance_tasks": IMBALANCE_TASKS,
        "lr_schedule": LR_SCHEDULES,
        "image_noise": tuple(IMAGE_NOISES),
        "action_noise": tuple(ACTION_NOISES),
        "action_noise_draw": tuple(ACTION_NOISE_DRAWS),
        "data_source": DATA_SOURCES,
    }
