"""Success rates of an evaluation into the run's TensorBoard log, next to its training curves.

``eval.py --checkpoint RUN`` and ``train.py`` evaluate a checkpoint; this writes what they measured at the
checkpoint's step, so that TensorBoard shows success against the step of every checkpoint evaluated (with
``eval.py --step N``, an earlier one). Tags: ``eval/<suite>/success_rate``, ``eval/<suite>/task<k>`` and
``eval/average``; an evaluation under test-time image noise goes under ``eval_<noise>/`` instead.
"""

from __future__ import annotations

import pathlib
import uuid


def evaluation_scalars(report: dict, image_noise: str | None = None) -> dict[str, float]:
    """``{tag: success rate}`` of an ``evaluate_run`` report (its ``suites`` and ``average``)."""
    prefix = "eval" if image_noise is None else f"eval_{image_noise}"
    scalars = {f"{prefix}/average": float(report["average"])}
    for suite, result in report["suites"].items():
        scalars[f"{prefix}/{suite}/success_rate"] = float(result["success_rate"])
        for task, task_result in enumerate(result["tasks"]):
            scalars[f"{prefix}/{suite}/task{task:02d}"] = float(task_result["success_rate"])
    return scalars


def log_evaluation(run_dir: str | pathlib.Path, report: dict, image_noise: str | None = None) -> pathlib.Path:
    """Appends the report's success rates at its ``checkpoint_step`` to ``RUN_DIR/tensorboard``; returns it."""
    from tensorboardX import SummaryWriter

    folder = pathlib.Path(run_dir) / "tensorboard"
    step = int(report["checkpoint_step"])
    # Event files are named by the second and host: a unique suffix keeps two evaluations in one second apart.
    writer = SummaryWriter(str(folder), filename_suffix=f".eval.{uuid.uuid4().hex[:8]}")
    try:
        for tag, value in evaluation_scalars(report, image_noise).items():
            writer.add_scalar(tag, value, step)
    finally:
        writer.close()
    return folder


__all__ = ["evaluation_scalars", "log_evaluation"]
