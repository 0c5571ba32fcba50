import numpy as np
import pytest

from mee_jax.data import rlds
from mee_jax.data.regimes import DataRegime, apply_regime
from mee_jax.data.synthetic import synthetic_episode


def _suite(num_tasks=10, demos=50, num_steps=2, image_size=2):
    return [
        synthetic_episode(1000 * task + demo, num_steps=num_steps, image_size=image_size, task_id=task)
        for task in range(num_tasks)
        for demo in range(demos)
    ]


def _counts(episodes):
    return np.bincount([e.task_id for e in episodes]).tolist()


def test_standard_regime_keeps_everything_untouched():
    suite = _suite(2, 3)
    kept, record = apply_regime(suite, DataRegime())
    assert all(a is b for a, b in zip(kept, suite)) and len(kept) == 6
    assert record["demos_per_task"] == {"0": 3, "1": 3}


def test_few_shot_counts_and_determinism():
    suite = _suite()
    kept, record = apply_regime(suite, DataRegime(few_shot_fraction=0.2, seed=7))
    assert _counts(kept) == [10] * 10
    again, _ = apply_regime(suite, DataRegime(few_shot_fraction=0.2, seed=7))
    assert [e.episode_id for e in again] == [e.episode_id for e in kept] == record["kept_episode_ids"]
    other, _ = apply_regime(suite, DataRegime(few_shot_fraction=0.2, seed=8))
    assert [e.episode_id for e in other] != [e.episode_id for e in kept]
    tiny, _ = apply_regime(suite, DataRegime(few_shot_fraction=0.001))
    assert _counts(tiny) == [1] * 10  # at least one demonstration per task


@pytest.mark.parametrize("minority", [10, 4, 1])
def test_imbalance_counts(minority):
    suite = _suite()
    kept, record = apply_regime(suite, DataRegime(imbalance_minority_demos=minority, seed=3))
    majority = record["majority_tasks"]
    assert len(majority) == 5 and len(set(majority)) == 5
    assert _counts(kept) == [40 if task in majority else minority for task in range(10)]
    again, _ = apply_regime(suite, DataRegime(imbalance_minority_demos=minority, seed=3))
    assert [e.episode_id for e in again] == [e.episode_id for e in kept]


def test_imbalance_with_the_authors_tasks_keeps_the_first_ids_as_minority():
    suite = _suite()
    regime = DataRegime(imbalance_minority_demos=10, imbalance_tasks="authors", seed=3)
    kept, record = apply_regime(suite, regime)
    assert _counts(kept) == [10] * 5 + [40] * 5
    assert record["majority_tasks"] == [5, 6, 7, 8, 9] and record["imbalance_tasks"] == "authors"
    # The rule generalises: the first (num_tasks - imbalance_majority_tasks) ids are the minority, whatever
    # the seed.
    kept, record = apply_regime(suite, DataRegime(imbalance_minority_demos=4, imbalance_majority_tasks=3,
                                                  imbalance_tasks="authors", seed=11))
    assert _counts(kept) == [4] * 7 + [40] * 3 and record["majority_tasks"] == [7, 8, 9]
    assert DataRegime.imbalanced(4, tasks="authors").imbalance_tasks == "authors"


def test_imbalance_tasks_is_validated():
    assert DataRegime().imbalance_tasks == "random"
    with pytest.raises(ValueError, match="imbalance_tasks must be one of random, authors; got 'first'"):
        DataRegime(imbalance_minority_demos=10, imbalance_tasks="first")
    with pytest.raises(ValueError, match="imbalance_tasks 'authors' needs an imbalance regime"):
        DataRegime(imbalance_tasks="authors")


@pytest.mark.parametrize("ratio, minority", [(4, 10), (10, 4), (40, 1), (0.25, 10)])
def test_imbalance_ratios(ratio, minority):
    regime = DataRegime.imbalanced(ratio)
    assert (regime.imbalance_majority_demos, regime.imbalance_minority_demos) == (40, minority)


def test_imbalance_needs_enough_demonstrations():
    with pytest.raises(
        rlds.DatasetError, match="dataset 'small': imbalance wants 40 demonstrations of task [0-9], it has 30"
    ):
        apply_regime(_suite(10, 30), DataRegime(imbalance_minority_demos=4), dataset="small")


def test_noise_regimes_corrupt_only_their_field_deterministically():
    suite = _suite(2, 3, num_steps=40, image_size=8)
    kept, _ = apply_regime(suite, DataRegime(image_noise="salt_and_pepper", seed=1))
    for clean, noisy in zip(suite, kept):
        np.testing.assert_array_equal(noisy.action, clean.action)
        corrupted = np.mean(np.any(noisy.image != clean.image, axis=-1))
        assert 0.1 < corrupted < 0.3
        assert not np.array_equal(noisy.image, noisy.wrist_image)
    again, _ = apply_regime(suite, DataRegime(image_noise="salt_and_pepper", seed=1))
    np.testing.assert_array_equal(again[4].image, kept[4].image)
    noisy_actions, _ = apply_regime(suite, DataRegime(action_noise="cauchy", seed=1))
    for clean, noisy in zip(suite, noisy_actions):
        np.testing.assert_array_equal(noisy.image, clean.image)
        assert not np.array_equal(noisy.action, clean.action)


def test_selection_does_not_depend_on_the_noise():
    suite = _suite(10, 10)
    clean, _ = apply_regime(suite, DataRegime(few_shot_fraction=0.3, seed=2))
    noisy, _ = apply_regime(suite, DataRegime(few_shot_fraction=0.3, action_noise="impulse", seed=2))
    assert [e.episode_id for e in clean] == [e.episode_id for e in noisy]


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"few_shot_fraction": 0.0}, r"few_shot_fraction must be in \(0, 1\]"),
        ({"few_shot_fraction": 0.2, "imbalance_minority_demos": 4}, "choose one"),
        ({"imbalance_minority_demos": 41}, r"must be in \[1, 40\]"),
        ({"image_noise": "fog"}, "unknown image_noise 'fog'"),
        ({"action_noise": "gauss"}, "unknown action_noise 'gauss'"),
        ({"imbalance_minority_demos": 1, "imbalance_majority_demos": 0}, r"^imbalance_majority_demos must be >= 1, got 0$"),
        ({"imbalance_majority_tasks": 0}, r"^imbalance_majority_tasks must be >= 1, got 0$"),
        ({"seed": -1}, r"^seed must be >= 0, got -1$"),
    ],
)
def test_invalid_regimes(fields, message):
    with pytest.raises(ValueError, match=message):
        DataRegime(**fields)


def test_empty_dataset_is_an_error():
    with pytest.raises(rlds.DatasetError, match="dataset 'nothing': no episodes"):
        apply_regime([], DataRegime(), dataset="nothing")
