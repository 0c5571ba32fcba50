"""Training metrics: JSONL (one line per logged step), TensorBoard event files, and a PNG of the curves.

    python -m mee_jax.training.metrics RUN_DIR [--out curves.png]     # MSE, MEE and error-entropy curves
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib

METRICS_FILE = "metrics.jsonl"


class MetricsWriter:
    """Appends step metrics to ``RUN_DIR/metrics.jsonl`` and ``RUN_DIR/tensorboard``.

    On resume the JSONL is truncated to the steps before the resume point, so that the file always describes
    one uninterrupted run.
    """

    def __init__(self, run_dir: str | pathlib.Path, resume_step: int = 0):
        from tensorboardX import SummaryWriter

        self.path = pathlib.Path(run_dir) / METRICS_FILE
        kept = [row for row in read_metrics(self.path) if row["step"] < resume_step] if self.path.exists() else []
        self.path.write_text("".join(json.dumps(row) + "\n" for row in kept))
        self._jsonl = self.path.open("a")
        self._tensorboard = SummaryWriter(str(pathlib.Path(run_dir) / "tensorboard"), purge_step=resume_step)

    def write(self, step: int, metrics: dict[str, float]) -> None:
        finite = {key: float(value) for key, value in metrics.items()}
        self._jsonl.write(json.dumps({"step": step, **finite}) + "\n")
        self._jsonl.flush()
        for key, value in finite.items():
            if math.isfinite(value):
                self._tensorboard.add_scalar(f"train/{key}", value, step)

    def close(self) -> None:
        self._jsonl.close()
        self._tensorboard.close()


def read_metrics(path: str | pathlib.Path) -> list[dict]:
    path = pathlib.Path(path)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}:{number}: not a JSON line ({error})") from None
    return rows


def pyplot():
    """matplotlib's ``pyplot`` on the Agg backend (PNG files, no display), imported at the first plot rather than
    with this module: most processes that log metrics never plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(figure, out: str | pathlib.Path, dpi: int) -> pathlib.Path:
    """Lays ``figure`` out, writes it to ``out`` (PNG) at ``dpi`` and closes it; returns the path."""
    figure.tight_layout()
    out = pathlib.Path(out)
    figure.savefig(out, dpi=dpi)
    pyplot().close(figure)
    return out


def plot_curves(run_dir: str | pathlib.Path, out: str | pathlib.Path) -> pathlib.Path:
    """Plots MSE, the MEE term (with the switch-on step) and the error entropy against the step."""
    plt = pyplot()
    rows = read_metrics(pathlib.Path(run_dir) / METRICS_FILE)
    if not rows:
        raise ValueError(f"{run_dir}: {METRICS_FILE} has no rows to plot")
    steps = [row["step"] for row in rows]
    panels = (("mse", "MSE"), ("mee", "MEE term (T-MEE value)"), ("error_entropy", "error entropy H₂ (nats)"))
    figure, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2))
    switch = next((row["step"] for row in rows if row.get("mee_weight", 0) > 0), None)
    for axis, (key, title) in zip(axes, panels):
        points = [(s, row[key]) for s, row in zip(steps, rows) if key in row and math.isfinite(row[key])]
        if points:
            axis.plot(*zip(*points), marker="." if len(points) < 50 else None)
        if switch is not None:
            axis.axvline(switch, color="grey", linestyle="--", linewidth=0.8, label="MEE on")
            axis.legend(loc="best", fontsize=8)
        axis.set_title(title, fontsize=10)
        axis.set_xlabel("step")
        axis.grid(alpha=0.3)
    return save_figure(figure, out, dpi=110)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Plot a run's training curves (MSE, MEE, error entropy).")
    parser.add_argument("run_dir")
    parser.add_argument("--out", default=None, help="PNG path (default: RUN_DIR/curves.png)")
    args = parser.parse_args(argv)
    out = plot_curves(args.run_dir, args.out or pathlib.Path(args.run_dir) / "curves.png")
    print(out)


if __name__ == "__main__":
    main()
