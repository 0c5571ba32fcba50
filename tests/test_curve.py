"""The success-vs-steps curve: matching held-out error to checkpoints, and the plot."""

from mee_jax.evaluation.curve import _held_out_mse_near, plot_curve


def test_held_out_mse_is_taken_from_the_logged_step_nearest_the_checkpoint():
    # metrics.jsonl counts steps from 0: row step 999 is the state after 1,000 updates, i.e. checkpoint 1000.
    rows = [{"step": 99, "loss": 1.0}, {"step": 999, "val_mse": 0.5}, {"step": 1999, "val_mse": 0.25}]
    assert _held_out_mse_near(rows, 1000) == 0.5
    assert _held_out_mse_near(rows, 1600) == 0.25
    assert _held_out_mse_near(rows, 1400) == 0.5
    assert _held_out_mse_near([{"step": 5, "loss": 1.0}], 10) is None


def test_plot_has_the_rate_and_its_interval(tmp_path):
    rows = [{"step": s, "success_rate": r, "ci95": [max(0, r - 0.1), min(1, r + 0.1)], "val_mse": v}
            for s, r, v in [(2500, 0.1, 0.2), (5000, 0.4, 0.1), (7500, 0.5, None)]]
    png = plot_curve(rows, tmp_path / "curve.png", title="test")
    assert png.stat().st_size > 10_000
