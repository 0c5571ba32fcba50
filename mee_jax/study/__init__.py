"""Studies of objectives: arms × regimes × seeds trained, evaluated and compared with intervals
(``python -m mee_jax.study``; :mod:`mee_jax.study.spec` for the tokens, :mod:`mee_jax.study.report` for the
output)."""

from mee_jax.study.spec import Arm, Regime, RunSpec, StudySpec, StudySpecError
from mee_jax.study.statistics import paired_difference, t_interval

__all__ = ["Arm", "Regime", "RunSpec", "StudySpec", "StudySpecError", "paired_difference", "t_interval"]
