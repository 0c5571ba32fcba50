"""Success rates of an evaluation into the run's TensorBoard log and ``metrics.jsonl``, next to its training curves.

``eval.py --checkpoint RUN`` and ``train.py`` evaluate a checkpoint; this writes what they measured at the
checkpoint's step, so that TensorBoard shows success against the step of every checkpoint evaluated (with
``eval.py --step N``, an earlier one). Tags: ``eval/<suite>/success_rate``, ``eval/<suite>/task<k>`` and
``eval/average``; an evaluation under test-time image noise goes under ``eval_<noise>/`` instead. The same rates
are appended to ``RUN_DIR/metrics.jsonl`` as one row, with ``step`` the index of the checkpoint's last step (the
file's convention: the training rows of a checkpoint of 6,000 steps end at step 5,999) and ``checkpoint_step``.
"""

from __future__ import annotations

import json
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
    """Appends the report's success rates at its ``checkpoint_step`` to ``RUN_DIR/tensorboard`` (returned) and
    one row to ``RUN_DIR/metrics.jsonl``."""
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
    row = {"step": step - 1, "checkpoint_step": step, **evaluation_scalars(report, image_noise)}
    with (pathlib.Path(run_dir) / "metrics.jsonl").open("a") as metrics:
        metrics.write(json.dumps(row) + "\n")
    return folder


__all__ = ["evaluation_scalars", "log_evaluation"]
