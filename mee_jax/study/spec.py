"""What a study trains: objectives (arms) × data regimes × seeds, each cell one ``TrainConfig``.

A study is written on the command line as short tokens, parsed here into frozen specs and validated in full
before anything is trained, so that a typo in the fifth regime fails at once, naming it:

* an **objective** token is ``head`` or ``head:field=value:...``. The head is a loss (``mse``, ``tmee``, ``cw_tmee``,
  ``ew_tmee``, ``variance``: MSE plus that regulariser), a base loss alone (``l1``, ``huber``) or ``base+loss``
  (``l1+tmee``: L1 + α·T-MEE). Fields are ``alpha``, ``sigma``, ``sigma_w``, ``adaptive_sigma_w``, ``granularity``
  (step, chunk, window), ``warmup_fraction``, ``huber_delta`` and ``match_gradient_scale`` (true: the base loss at
  the regulariser's gradient scale, :class:`mee_jax.Objective`); a value may list alternatives with ``|`` and the
  token expands to their product, so ``tmee:alpha=0.1|1:sigma=0.25|0.5|1`` is the paper's σ × α sensitivity grid
  (6 arms);
* a **regime** token is ``standard`` or ``+``-joined parts ``few_shot=R``, ``imbalance=M`` (M demonstrations for
  the minority tasks, :class:`mee_jax.data.regimes.DataRegime`'s majority of 40 for the others),
  ``action_noise=KIND``, ``action_noise_draw=per_batch`` (the noise drawn anew on every batch's normalised
  targets, the authors' code), ``image_noise=KIND``, ``imbalance_tasks=authors`` (tasks 0-4 the minority, with
  ``imbalance=M``), e.g. ``few_shot=0.2+action_noise=cauchy``.

A seed sets ``TrainConfig.seed`` (the policy's initialisation and the batch order). The dataset and the regime's
draws (which demonstrations a few-shot run keeps, the noise added) use ``data.seed``, fixed for the whole study
unless ``vary_data_seed`` makes it follow the seed. The base config is a preset with ``--set FIELD=VALUE``
assignments, FIELD a dotted name of :class:`~mee_jax.training.config.TrainConfig` (``steps=6000``,
``objective.sigma=1``, ``data.few_shot_fraction=0.2``).
"""

from __future__ import annotations

import dataclasses
import itertools
import re

from mee_jax.losses import BASE_LOSSES, OBJECTIVE_LOSSES, Objective
from mee_jax.training.config import PRESET_FACTORIES, TrainConfig, parse_flag, preset

LOSSES = OBJECTIVE_LOSSES
# The heads an objective token may start with: a loss (MSE plus it), a base loss alone, or ``base+loss``.
HEADS = (*dict.fromkeys((*LOSSES, *BASE_LOSSES)), *(f"{base}+{loss}" for base in BASE_LOSSES[1:] for loss in LOSSES[1:]))
# The evaluation condition of a run trained with a parameter average (``ema_decay`` > 0) run with its last step's
# parameters instead, on the same checkpoint and initial states: the average's effect, paired run by run.
RAW_PARAMS = "raw_params"

# Objective fields an arm may set: every field of mee_jax.Objective but the loss and the base loss (the token's
# head). Their values are parsed as train.py parses the flags of the same fields, --objective.FIELD
# (mee_jax.training.config.parse_flag).
_OBJECTIVE_FIELDS = tuple(field.name for field in dataclasses.fields(Objective)
                          if field.name not in ("loss", "base_loss"))
# Regime part name -> the field of DataRegime it sets.
_REGIME_PARTS = {
    "few_shot": "few_shot_fraction",
    "imbalance": "imbalance_minority_demos",
    "action_noise": "action_noise",
    "action_noise_draw": "action_noise_draw",
    "image_noise": "image_noise",
    "imbalance_tasks": "imbalance_tasks",
}


class StudySpecError(ValueError):
    """A study specification that cannot be run (an unknown objective, regime, field or value)."""


@dataclasses.dataclass(frozen=True)
class Arm:
    """One objective: ``base`` loss plus the regulariser ``loss`` (``mse``: none) with the fields of
    :class:`~mee_jax.Objective` in ``settings`` (the rest from the base config)."""

    loss: str
    settings: tuple[tuple[str, object], ...] = ()
    base: str = "mse"

    @property
    def head(self) -> str:
        """The token's head: ``tmee``, ``l1`` (L1 alone) or ``l1+tmee``."""
        if self.base == "mse":
            return self.loss
        return self.base if self.loss == "mse" else f"{self.base}+{self.loss}"

    @property
    def name(self) -> str:
        """``tmee``, ``tmee_alpha1_sigma0.5`` or ``l1+tmee``: a label and a directory name."""
        # A field named after the base loss drops that prefix: ``huber_delta0.1``, not ``huber_huber_delta0.1``.
        return "_".join([self.head, *(f"{key.removeprefix(self.base + '_')}{_format(value)}"
                                      for key, value in self.settings)])

    @property
    def is_baseline(self) -> bool:
        return self.loss == "mse" and self.base == "mse"

    def overrides(self) -> dict:
        """The fields of :class:`~mee_jax.Objective` this arm sets."""
        return {"loss": self.loss, **({"base_loss": self.base} if self.base != "mse" else {}), **dict(self.settings)}


@dataclasses.dataclass(frozen=True)
class Regime:
    """One training-data regime: the fields of :class:`~mee_jax.data.regimes.DataRegime` to set (none: the
    standard regime)."""

    name: str
    fields: tuple[tuple[str, object], ...] = ()

    def overrides(self) -> dict:
        """The fields of :class:`~mee_jax.data.regimes.DataRegime` this regime sets."""
        return dict(self.fields)

    @property
    def image_noise(self) -> str | None:
        return dict(self.fields).get("image_noise")

    @property
    def imbalanced(self) -> bool:
        return "imbalance_minority_demos" in dict(self.fields)


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One cell of the study: an arm trained under a regime with a seed; ``config`` is what train() gets."""

    arm: Arm
    regime: Regime
    seed: int
    config: TrainConfig

    @property
    def key(self) -> str:
        """``regime/arm/seedN``: the run's directory under the study's ``runs/``."""
        return f"{self.regime.name}/{self.arm.name}/seed{self.seed}"


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """The base config, and the arms, regimes and seeds crossed over it."""

    base: TrainConfig
    arms: tuple[Arm, ...]
    regimes: tuple[Regime, ...]
    seeds: tuple[int, ...]
    vary_data_seed: bool = False
    finished_elsewhere: frozenset[str] = frozenset()
    """Keys (``regime/arm/seedN``) of cells whose results another study directory holds (a study continued on
    another machine, :func:`mee_jax.study.results.finished_elsewhere`): this one neither runs nor reports them."""

    def __post_init__(self):
        if not self.arms or not self.regimes or not self.seeds:
            raise StudySpecError("a study needs at least one objective, one regime and one seed")
        for kind, names in (("objective", [a.name for a in self.arms]), ("regime", [r.name for r in self.regimes])):
            duplicates = sorted({n for n in names if names.count(n) > 1})
            if duplicates:
                raise StudySpecError(f"{kind} {duplicates[0]!r} is listed twice")
        if len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
            raise StudySpecError(f"seeds must be distinct and >= 0, got {list(self.seeds)}")
        self.runs()  # every cell's TrainConfig validates before anything is trained

    def runs(self) -> list[RunSpec]:
        """Every cell, regime-major then seed then arm, so that a partial study has whole seed pairs first; none of
        :attr:`finished_elsewhere`."""
        cells = []
        for regime, seed, arm in itertools.product(self.regimes, self.seeds, self.arms):
            if f"{regime.name}/{arm.name}/seed{seed}" in self.finished_elsewhere:
                continue
            changes = {**{f"objective.{name}": value for name, value in arm.overrides().items()},
                       **{f"data.{name}": value for name, value in regime.overrides().items()},
                       "seed": seed, "eval_trials": 0}
            if self.vary_data_seed:
                changes["data.seed"] = seed
            try:
                config = self.base.override(changes)
            except ValueError as error:
                raise StudySpecError(f"objective {arm.name!r} under regime {regime.name!r}: {error}") from None
            cells.append(RunSpec(arm, regime, seed, config))
        return cells

    @property
    def baseline(self) -> Arm | None:
        """The MSE arm the others are compared with (None if the study has none)."""
        return next((arm for arm in self.arms if arm.is_baseline), None)

    def to_dict(self) -> dict:
        return {
            "base": self.base.to_dict(),
            "objectives": [{"name": a.name, **a.overrides()} for a in self.arms],
            "regimes": [{"name": r.name, **r.overrides()} for r in self.regimes],
            "seeds": list(self.seeds),
            "vary_data_seed": self.vary_data_seed,
            **({"finished_elsewhere": sorted(self.finished_elsewhere)} if self.finished_elsewhere else {}),
        }


def _format(value: object) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _parse_value(token: str, name: str, text: str) -> object:
    """``text`` as train.py's flag of the field ``name`` (dotted) would parse it; a StudySpecError naming the
    token otherwise."""
    try:
        return parse_flag(name, text)
    except ValueError as error:
        raise StudySpecError(f"{token!r}: {error}") from None


def parse_objectives(tokens: list[str]) -> tuple[Arm, ...]:
    """Arms from objective tokens (module docstring); ``|`` alternatives expand to their product."""
    arms = []
    for token in tokens:
        head, *assignments = token.split(":")
        if head not in HEADS:
            raise StudySpecError(f"unknown objective {head!r} in {token!r}; choose from {', '.join(LOSSES)}, "
                                 f"a base loss ({', '.join(BASE_LOSSES[1:])}) or base+loss (l1+tmee)")
        base, _, loss = head.rpartition("+") if "+" in head else ("mse", "", head)
        if loss in BASE_LOSSES[1:]:  # a base loss alone
            base, loss = loss, "mse"
        choices = []
        for assignment in assignments:
            key, _, text = assignment.partition("=")
            if key not in _OBJECTIVE_FIELDS or not text:
                raise StudySpecError(f"{token!r}: expected field=value with a field among "
                                     f"{', '.join(_OBJECTIVE_FIELDS)}, got {assignment!r}")
            choices.append([(key, _parse_value(token, f"objective.{key}", value)) for value in text.split("|")])
        arms += [Arm(loss, tuple(combination), base) for combination in itertools.product(*choices)]
    return tuple(arms)


def parse_regimes(tokens: list[str]) -> tuple[Regime, ...]:
    """Regimes from regime tokens (module docstring)."""
    regimes = []
    for token in tokens:
        if token == "standard":
            regimes.append(Regime("standard"))
            continue
        fields = []
        for part in token.split("+"):
            key, _, text = part.partition("=")
            if key not in _REGIME_PARTS or not text:
                raise StudySpecError(f"unknown regime {part!r} in {token!r}; expected standard or "
                                     f"{', '.join(f'{k}=...' for k in _REGIME_PARTS)}")
            field = _REGIME_PARTS[key]
            fields.append((field, _parse_value(token, f"data.{field}", text)))
        regimes.append(Regime(re.sub(r"[^A-Za-z0-9_.=+-]", "_", token), tuple(fields)))
    return tuple(regimes)


def parse_seeds(text: str) -> tuple[int, ...]:
    """``5`` -> seeds 0..4; ``0,3,7`` -> those seeds; ``10-14`` -> seeds 10..14 (``3-3``: seed 3 alone)."""
    try:
        if "," in text:
            return tuple(int(part) for part in text.split(","))
        first, last = (int(part) for part in text.split("-")) if "-" in text else (None, None)
        count = int(text) if first is None else None
    except ValueError:
        raise StudySpecError(f"seeds: expected a count, a comma-separated list or a range A-B, got {text!r}") from None
    if first is not None:
        if last < first:
            raise StudySpecError(f"seeds: a range must not end before it starts, got {text!r}")
        return tuple(range(first, last + 1))
    if count < 1:
        raise StudySpecError(f"seeds: a count must be >= 1, got {count}")
    return tuple(range(count))


def base_config(preset_name: str, assignments: list[str]) -> TrainConfig:
    """The preset with ``FIELD=VALUE`` assignments, FIELD a dotted field name (underscores or dashes) and VALUE
    parsed as train.py parses its flag: the config of ``train.py --preset NAME --FIELD VALUE ...``."""
    if preset_name not in PRESET_FACTORIES:
        raise StudySpecError(f"unknown preset {preset_name!r}; choose from {', '.join(sorted(PRESET_FACTORIES))}")
    changes = {}
    for assignment in assignments:
        key, equals, text = assignment.partition("=")
        if not key or not equals:
            raise StudySpecError(f"--set expects field=value, got {assignment!r}")
        name = key.replace("-", "_")
        try:
            changes[name] = parse_flag(name, text)
        except ValueError as error:
            raise StudySpecError(f"--set {assignment}: {error}") from None
    try:
        return preset(preset_name, changes)
    except ValueError as error:
        raise StudySpecError(f"invalid base config (--preset {preset_name} --set ...): {error}") from None
