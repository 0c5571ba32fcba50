import numpy as np
import pytest

from mee_jax.data.stats import (
    NormalizationStats,
    compute_stats,
    normalize_actions,
    normalize_state,
    unnormalize_actions,
)


def _data(seed=0):
    rng = np.random.default_rng(seed)
    states = [rng.normal(2.0, 3.0, (n, 8)).astype(np.float32) for n in (30, 50, 20)]
    for state in states:
        state[:, 5] = 0.7  # a constant dimension (e.g. a fixed orientation)
    actions = [rng.standard_t(3, (n, 7)).astype(np.float32) * 0.2 for n in (30, 50, 20)]
    for action in actions:
        action[:, 6] = np.where(rng.random(len(action)) < 0.5, -1.0, 1.0)  # gripper
        action[:, 4] = 0.0  # a constant action dimension
    return states, actions


def test_statistics_against_numpy():
    states, actions = _data()
    stats = compute_stats(states, actions)
    all_states, all_actions = (
        np.concatenate(states).astype(np.float64),
        np.concatenate(actions).astype(np.float64),
    )
    np.testing.assert_allclose(stats.state_mean, all_states.mean(0), rtol=1e-6, atol=1e-6)
    expected_std = all_states.std(0)
    expected_std[5] = 1e-2  # floored
    np.testing.assert_allclose(stats.state_std, expected_std, rtol=1e-6)
    sorted_actions = np.sort(all_actions, axis=0)
    # linear-interpolation percentile of 100 values: q01 sits between the 1st and 2nd order statistics
    q01 = sorted_actions[0] + 0.99 * (sorted_actions[1] - sorted_actions[0])
    q99 = sorted_actions[98] + 0.01 * (sorted_actions[99] - sorted_actions[98])
    np.testing.assert_allclose(stats.action_q01, q01, rtol=1e-5)
    np.testing.assert_allclose(stats.action_q99, q99, rtol=1e-5)
    np.testing.assert_array_equal(stats.action_passthrough, [False] * 6 + [True])


def test_action_map_sends_percentiles_to_unit_bounds_and_passes_the_gripper_through():
    states, actions = _data()
    stats = compute_stats(states, actions)
    bounds = np.stack([stats.action_q01, stats.action_q99])
    normalized = normalize_actions(bounds, stats)
    np.testing.assert_allclose(normalized[:, [0, 1, 2, 3, 5]], [[-1] * 5, [1] * 5], atol=1e-5)
    np.testing.assert_array_equal(normalized[:, 4], [0, 0])  # constant dimension: floored range, centred
    gripper = np.array([[0, 0, 0, 0, 0, 0, -1.0], [0, 0, 0, 0, 0, 0, 1.0]], np.float32)
    np.testing.assert_array_equal(normalize_actions(gripper, stats)[:, 6], [-1, 1])
    z = normalize_state(np.concatenate(states), stats)
    np.testing.assert_allclose(z[:, :5].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(z[:, :5].std(0), 1, atol=1e-4)


def test_unnormalize_inverts_normalize_including_outliers():
    states, actions = _data()
    stats = compute_stats(states, actions)
    raw = np.concatenate(actions)
    raw[0, 0] = 25.0  # far beyond q99: must not be clipped
    back = unnormalize_actions(normalize_actions(raw, stats), stats)
    np.testing.assert_allclose(back, raw, rtol=1e-5, atol=1e-6)


def test_json_round_trip(tmp_path):
    stats = compute_stats(*_data())
    stats.save(tmp_path / "stats.json")
    loaded = NormalizationStats.load(tmp_path / "stats.json")
    for name in stats.to_dict():
        np.testing.assert_array_equal(getattr(loaded, name), getattr(stats, name))
    assert loaded.action_passthrough.dtype == bool


def test_missing_keys_are_named():
    data = compute_stats(*_data()).to_dict()
    del data["state_std"]
    with pytest.raises(ValueError, match="state_std"):
        NormalizationStats.from_dict(data)
