import jax
import numpy as np
import pytest

from mee_jax import batch as contract
from mee_jax.data import loader, rlds
from mee_jax.data.regimes import DataRegime
from mee_jax.data.stats import NormalizationStats
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode
from mee_jax.data.tokenizer import InstructionTokenizer

IDENTITY = NormalizationStats(
    state_mean=np.zeros(8, np.float32),
    state_std=np.ones(8, np.float32),
    action_center=np.zeros(7, np.float32),
    action_half_range=np.ones(7, np.float32),
    action_q01=-np.ones(7, np.float32),
    action_q99=np.ones(7, np.float32),
    action_passthrough=np.zeros(7, bool),
)


def _labelled_episodes(lengths=(3, 7, 1)):
    """Episodes whose frames, states and actions encode (episode, time), so windows can be read off."""
    episodes = []
    for e, n in enumerate(lengths):
        episode = synthetic_episode(e, num_steps=n, image_size=4, task_id=e)
        time = np.arange(n, dtype=np.float32)
        image = np.broadcast_to(
            (10 * e + np.arange(n, dtype=np.uint8))[:, None, None, None], (n, 4, 4, 3)
        ).copy()
        state = np.zeros((n, 8), np.float32)
        state[:, 0], state[:, 1] = e, time
        action = np.zeros((n, 7), np.float32)
        action[:, 0], action[:, 1] = e, time
        episodes.append(
            rlds.Episode(
                image, image + 100, state, action, episode.reward, episode.instruction, e, episode.metadata,
                object_state=np.zeros((n, SYNTHETIC_OBJECT_STATE_DIM), np.float32),
            )
        )
    return episodes


def _store(episodes):
    tokenizer = InstructionTokenizer.from_texts(e.instruction for e in episodes)
    return loader.build_store(episodes, IDENTITY, tokenizer), tokenizer


def test_windows_at_episode_start_and_end_by_hand():
    store, _ = _store(_labelled_episodes((3,)))
    batch = loader.gather_windows(store, np.array([0, 2]), history=3, chunk=2)
    # window ending at t=0: two padded history steps repeating frame 0
    np.testing.assert_array_equal(batch["obs_mask"][0], [False, False, True])
    np.testing.assert_array_equal(batch["image"][0, :, 0, 0, 0], [0, 0, 0])
    np.testing.assert_array_equal(batch["action_mask"][0], [[False, False], [False, False], [True, True]])
    np.testing.assert_array_equal(batch["actions"][0, 2, :, 1], [0, 1])
    # window ending at t=2 (the last step): the chunk of t=2 runs past the end
    np.testing.assert_array_equal(batch["obs_mask"][1], [True, True, True])
    np.testing.assert_array_equal(batch["image"][1, :, 0, 0, 0], [0, 1, 2])
    np.testing.assert_array_equal(batch["wrist_image"][1, :, 0, 0, 0], [100, 101, 102])
    np.testing.assert_array_equal(batch["state"][1, :, 1], [0, 1, 2])
    np.testing.assert_array_equal(batch["action_mask"][1], [[True, True], [True, True], [True, False]])
    np.testing.assert_array_equal(batch["actions"][1, :, :, 1], [[0, 1], [1, 2], [2, 2]])


def test_windows_match_a_loop_reference_for_every_step():
    episodes = _labelled_episodes()
    store, tokenizer = _store(episodes)
    history, chunk = 4, 3
    samples = [(e, t) for e, episode in enumerate(episodes) for t in range(episode.num_steps)]
    batch = loader.gather_windows(store, np.arange(len(samples)), history, chunk)
    for row, (e, t) in enumerate(samples):
        n = episodes[e].num_steps
        assert batch["task_id"][row] == e
        np.testing.assert_array_equal(
            batch["instruction_tokens"][row], tokenizer.encode([episodes[e].instruction])[0]
        )
        for i in range(history):
            tau = t - history + 1 + i
            assert batch["obs_mask"][row, i] == (tau >= 0)
            frame = max(tau, 0)
            np.testing.assert_array_equal(batch["image"][row, i], episodes[e].image[frame])
            np.testing.assert_array_equal(batch["state"][row, i], episodes[e].state[frame])
            for k in range(chunk):
                u = frame + k
                assert batch["action_mask"][row, i, k] == (tau >= 0 and u < n), (e, t, i, k)
                np.testing.assert_array_equal(batch["actions"][row, i, k], episodes[e].action[min(u, n - 1)])


def test_batch_follows_the_contract(tmp_path):
    episodes = [synthetic_episode(seed, num_steps=12, image_size=16, task_id=seed % 3) for seed in range(6)]
    dataset_dir = rlds.write_dataset(episodes, root=tmp_path, name="toy", image_size=16, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    loader.save_dataset_statistics(dataset_dir, episodes)
    data = loader.load_training_data(dataset_dir, batch_size=8, history=3, chunk=5, seed=1)
    batch = next(iter(data.loader))
    reference = contract.synthetic_batch(0, batch_size=8, history=3, chunk=5, image_size=16)
    assert set(batch) == set(contract.BATCH_KEYS)
    for key in contract.BATCH_KEYS:
        assert batch[key].dtype == reference[key].dtype, key
        assert batch[key].shape == reference[key].shape, key
    # normalised with the statistics saved next to the dataset
    steps = np.concatenate([e.action for e in episodes])
    q01, q99 = np.quantile(steps.astype(np.float64), [0.01, 0.99], axis=0)
    expected = (steps[:, :6] - (q01[:6] + q99[:6]) / 2) / ((q99[:6] - q01[:6]) / 2)
    np.testing.assert_allclose(data.loader.store.actions[:, :6], expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(data.loader.store.actions[:, 6], steps[:, 6])  # +-1 gripper kept
    assert data.regime_record["demos_per_task"] == {"0": 2, "1": 2, "2": 2}


def test_seeded_shuffle_covers_every_step_once_per_epoch():
    store, _ = _store(_labelled_episodes((5, 6, 4)))  # 15 samples
    batches = loader.BatchLoader(store, batch_size=4, history=1, chunk=1, seed=3, drop_remainder=False)
    assert batches.batches_per_epoch == 4
    epoch0 = list(batches.epoch(0))
    assert [len(b["task_id"]) for b in epoch0] == [4, 4, 4, 3]
    seen = sorted((int(a[0]), int(a[1])) for b in epoch0 for a in b["actions"][:, 0, 0])
    assert seen == [(e, t) for e, n in enumerate((5, 6, 4)) for t in range(n)]
    again = list(
        loader.BatchLoader(store, batch_size=4, history=1, chunk=1, seed=3, drop_remainder=False).epoch(0)
    )
    for first, second in zip(epoch0, again):
        np.testing.assert_array_equal(first["actions"], second["actions"])
    epoch1 = list(batches.epoch(1))
    assert not all(np.array_equal(a["actions"], b["actions"]) for a, b in zip(epoch0, epoch1))


def test_drop_remainder_and_infinite_iteration():
    store, _ = _store(_labelled_episodes((5, 6, 4)))
    batches = loader.BatchLoader(store, batch_size=4, history=2, chunk=2, seed=0)
    assert batches.batches_per_epoch == 3
    stream = iter(batches)
    sizes = [len(next(stream)["task_id"]) for _ in range(7)]  # crosses two epoch boundaries
    assert sizes == [4] * 7
    with pytest.raises(rlds.DatasetError, match="batch_size 16 exceeds the 15 samples"):
        loader.BatchLoader(store, batch_size=16, history=2, chunk=2)


def test_stream_resumes_mid_epoch_with_the_same_batches():
    store, _ = _store(_labelled_episodes((5, 6, 4)))
    batches = loader.BatchLoader(store, batch_size=4, history=2, chunk=2, seed=5)  # 3 batches per epoch
    stream = iter(batches)
    uninterrupted = [next(stream)["actions"] for _ in range(8)]
    resumed = batches.from_batch(4)
    for expected in uninterrupted[4:]:
        np.testing.assert_array_equal(next(resumed)["actions"], expected)


def test_split_for_devices():
    batch = contract.synthetic_batch(0, batch_size=8)
    split = loader.split_for_devices(batch, 4)
    assert split["image"].shape == (4, 2, *batch["image"].shape[1:])
    np.testing.assert_array_equal(split["actions"][1, 0], batch["actions"][2])
    with pytest.raises(ValueError, match="8 windows does not split evenly over 3 devices"):
        loader.split_for_devices(batch, 3)


def test_prefetch_to_device_keeps_order_values_and_sharding():
    batches = [contract.synthetic_batch(seed, batch_size=4) for seed in range(5)]
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:4]), ("data",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    fetched = list(loader.prefetch_to_device(iter(batches), size=2, sharding=sharding))
    assert len(fetched) == 5
    for original, device_batch in zip(batches, fetched):
        assert isinstance(device_batch["image"], jax.Array)
        assert device_batch["image"].sharding == sharding
        for key in original:
            np.testing.assert_array_equal(np.asarray(device_batch[key]), original[key])


def test_prefetch_re_raises_producer_errors():
    def failing():
        yield contract.synthetic_batch(0)
        raise RuntimeError("episode 7 is broken")

    stream = loader.prefetch_to_device(failing())
    next(stream)
    with pytest.raises(RuntimeError, match="episode 7 is broken"):
        next(stream)


def test_inconsistent_shapes_across_episodes_are_named():
    episodes = _labelled_episodes()
    episodes.append(synthetic_episode(9, num_steps=3, image_size=8, task_id=1))
    tokenizer = InstructionTokenizer.from_texts(e.instruction for e in episodes)
    with pytest.raises(
        rlds.DatasetError,
        match=r"dataset 'toy', episode 3 \('task01_seed00009'\): key 'observation/image' has per-step shape "
        r"\(8, 8, 3\), episode 0 has \(4, 4, 3\)",
    ):
        loader.build_store(episodes, IDENTITY, tokenizer, dataset="toy")


def test_regime_is_applied_before_loading(tmp_path):
    episodes = [synthetic_episode(seed, num_steps=4, image_size=4, task_id=seed % 2) for seed in range(10)]
    dataset_dir = rlds.write_dataset(episodes, root=tmp_path, name="toy", image_size=4, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    data = loader.load_training_data(
        dataset_dir, batch_size=2, history=1, chunk=1, regime=DataRegime(few_shot_fraction=0.4)
    )
    assert data.loader.store.num_steps == 4 * 4  # 2 of 5 demos of each of 2 tasks
    assert data.regime_record["few_shot_fraction"] == 0.4


@pytest.mark.parametrize(
    "batch_size, max_windows, message",
    [(0, 4, "got 0 and 4"), (2, 0, "got 2 and 0"), (-1, 4, "got -1 and 4")],
)
def test_validation_batches_refuse_non_positive_counts(batch_size, max_windows, message):
    store, _ = _store(_labelled_episodes())
    with pytest.raises(ValueError, match=f"batch_size and max_windows must be >= 1, {message}"):
        loader.validation_batches(store, history=2, chunk=2, batch_size=batch_size, max_windows=max_windows)


def test_a_negative_loader_seed_is_refused():
    store, _ = _store(_labelled_episodes())
    with pytest.raises(ValueError, match="^seed must be >= 0, got -3$"):
        loader.BatchLoader(store, batch_size=2, history=1, chunk=1, seed=-3)


def test_per_batch_action_noise_is_drawn_anew_each_batch_and_resumes_exactly():
    store, _ = _store(_labelled_episodes((5, 6, 4)))
    clean_store_actions = store.actions.copy()
    clean = loader.BatchLoader(store, batch_size=4, history=2, chunk=2, seed=5)
    noisy = loader.BatchLoader(store, batch_size=4, history=2, chunk=2, seed=5, action_noise="cauchy")
    clean_batches, noisy_stream = iter(clean), iter(noisy)
    pairs = [(next(clean_batches), next(noisy_stream)) for _ in range(8)]
    offsets = []
    for clean_batch, noisy_batch in pairs:
        # The same windows (the noise does not change the batch order or the other keys) ...
        for key in ("image", "state", "task_id"):
            np.testing.assert_array_equal(noisy_batch[key], clean_batch[key])
        offset = noisy_batch["actions"] - clean_batch["actions"]
        # ... every target inside the unit range moved by Cauchy noise (a zero draw has probability 0; those
        # outside, the labels' time steps, may be clipped back to their clean value), within the clip.
        inside = np.abs(clean_batch["actions"]) < 1
        assert inside.sum() > 10 and np.all(offset[inside] != 0)
        bound_low = np.minimum(clean_batch["actions"], -1.0)
        bound_high = np.maximum(clean_batch["actions"], 1.0)
        assert np.all((noisy_batch["actions"] >= bound_low) & (noisy_batch["actions"] <= bound_high))
        offsets.append(offset)
    # Batch 3 revisits the steps of batch 0 in epoch 1, with another draw.
    assert not np.allclose(offsets[0], offsets[3])
    np.testing.assert_array_equal(store.actions, clean_store_actions)  # the store keeps the clean targets
    resumed = noisy.from_batch(4)
    for _, noisy_batch in pairs[4:]:
        np.testing.assert_array_equal(next(resumed)["actions"], noisy_batch["actions"])


def test_the_regime_draws_action_noise_once_or_hands_it_to_the_loader(tmp_path):
    episodes = [synthetic_episode(seed, num_steps=4, image_size=4, task_id=seed % 2) for seed in range(4)]
    dataset_dir = rlds.write_dataset(episodes, root=tmp_path, name="toy", image_size=4,
                                     object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    clean = loader.load_training_data(dataset_dir, batch_size=2, history=1, chunk=1)
    once = loader.load_training_data(dataset_dir, batch_size=2, history=1, chunk=1,
                                     regime=DataRegime(action_noise="cauchy"))
    per_batch = loader.load_training_data(dataset_dir, batch_size=2, history=1, chunk=1,
                                          regime=DataRegime(action_noise="cauchy", action_noise_draw="per_batch"))
    assert once.loader.action_noise is None and per_batch.loader.action_noise == "cauchy"
    assert not np.array_equal(once.loader.store.actions, clean.loader.store.actions)
    np.testing.assert_array_equal(per_batch.loader.store.actions, clean.loader.store.actions)
    assert per_batch.regime_record["action_noise_draw"] == "per_batch"
    with pytest.raises(ValueError, match="action_noise_draw 'per_batch' needs an action_noise"):
        DataRegime(action_noise_draw="per_batch")
    with pytest.raises(ValueError, match="action_noise_draw must be one of once, per_batch; got 'sometimes'"):
        DataRegime(action_noise="cauchy", action_noise_draw="sometimes")
