"""Evaluation success rates in the run's TensorBoard log, read back from the event file's bytes."""

import json
import struct

import pytest

from mee_jax.evaluation.tensorboard import evaluation_scalars, log_evaluation

REPORT = {
    "checkpoint_step": 6000,
    "average": 0.25,
    "suites": {"spatial": {"success_rate": 0.25, "tasks": [{"success_rate": 0.5}, {"success_rate": 0.0}]}},
}


def _records(path):
    """The payloads of a TFRecord file: (length u64, crc u32, data, crc u32) each."""
    data, records, offset = path.read_bytes(), [], 0
    while offset < len(data):
        (length,) = struct.unpack_from("<Q", data, offset)
        records.append(data[offset + 12:offset + 12 + length])
        offset += 12 + length + 4
    return records


def _scalars(folder):
    from tensorboardX.proto import event_pb2

    found = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        for record in _records(path):
            event = event_pb2.Event.FromString(record)
            for value in event.summary.value:
                found[value.tag] = (event.step, value.simple_value)
    return found


def test_tags_of_a_hand_made_report():
    assert evaluation_scalars(REPORT) == {
        "eval/average": 0.25, "eval/spatial/success_rate": 0.25,
        "eval/spatial/task00": 0.5, "eval/spatial/task01": 0.0,
    }
    assert set(evaluation_scalars(REPORT, "gaussian")) == {
        "eval_gaussian/average", "eval_gaussian/spatial/success_rate",
        "eval_gaussian/spatial/task00", "eval_gaussian/spatial/task01",
    }


def test_the_event_file_holds_each_rate_at_the_checkpoint_step(tmp_path):
    folder = log_evaluation(tmp_path, REPORT)
    assert folder == tmp_path / "tensorboard"
    found = _scalars(folder)
    assert found == {tag: (6000, pytest.approx(value)) for tag, value in evaluation_scalars(REPORT).items()}
    # A second evaluation (another step, under noise) adds a file and keeps the first one's.
    log_evaluation(tmp_path, {**REPORT, "checkpoint_step": 8000}, "motion_blur")
    found = _scalars(folder)
    assert found["eval/average"] == (6000, 0.25) and found["eval_motion_blur/average"] == (8000, 0.25)


def test_the_rates_are_appended_to_metrics_jsonl_after_the_training_rows(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"step": 5999, "loss": 0.5}\n')
    log_evaluation(tmp_path, REPORT)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows == [{"step": 5999, "loss": 0.5},
                    {"step": 5999, "checkpoint_step": 6000, "eval/average": 0.25, "eval/spatial/success_rate": 0.25,
                     "eval/spatial/task00": 0.5, "eval/spatial/task01": 0.0}]
