"""The retrieval-trained encoder: probes, keys, the loss, a memory trained end to end, and
the evidence that its weights decide (noise in their place falls to random)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from mgmm_jax.errors import MgmmError
from mgmm_jax.memory.probes import path_features, probe_points, tower_keys
from mgmm_jax.world.polyline import resample

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

TEST_DATA = Path(__file__).resolve().parent / "data" / "paper-instances"
HELD_OUT = range(100, 106)  # random-4 instances no shipped memory was trained on


def test_probe_points_are_the_most_visited_squares():
    pts = np.array([[0.5, 0.5]] * 5 + [[3.5, 0.5]] * 3 + [[7.5, 2.5]] * 1, np.float32)
    owner = np.zeros(len(pts), np.int32)  # pair 0, cluster 0 (C = 2)
    probes = probe_points(pts, owner, n_pairs=2, n_c=2, m=2)
    assert probes.shape == (2, 2, 2)
    np.testing.assert_allclose(probes[0], [[0.5, 0.5], [3.5, 0.5]])
    np.testing.assert_array_equal(probes[1], 0.0)  # a pair with no path


def test_path_features_hold_the_path_and_its_length():
    xy = np.array([[1.0, 1.0], [11.0, 1.0]])
    pts = resample(xy, 0.5)
    feats = path_features(pts, np.zeros(len(pts), np.int32), np.array([[10.0]]), (0.0, 0.0),
                          50.0, grid=25, spacing=0.5)
    assert feats.shape == (1, 626)
    assert feats[0, :-1].sum() == pytest.approx(0.5 * len(pts))
    assert feats[0, -1] == pytest.approx(10.0 / 50.0)
    assert np.count_nonzero(feats[0, :-1]) == 6  # squares 0..5 of row 0 (2 m each)


def test_the_loss_prefers_the_cheap_path_nearest():
    import jax.numpy as jnp

    from mgmm_jax.memory.ranking import RankConfig, rank_loss

    cost = jnp.array([[[10.0, 10.2, 30.0, jnp.inf]]])  # K=1, M=1, C=4 (one padding)
    good = jnp.array([[[0.0, 0.1, 9.0, 0.0]]])
    bad = jnp.array([[[9.0, 9.0, 0.0, 0.0]]])
    for cfg in (RankConfig(), RankConfig(graded=False), RankConfig(loss="triplet")):
        assert float(rank_loss(good, cost, cfg)) < float(rank_loss(bad, cost, cfg))


def test_bad_settings_are_refused():
    from mgmm_jax.memory.ranking import RankConfig

    with pytest.raises(MgmmError, match="loss 'hinge'"):
        RankConfig(loss="hinge")


def test_a_memory_trained_for_retrieval_round_trips(tmp_path):
    from memory_fixture import small_memory

    from mgmm_jax.memory.bundle import load_memory, save_memory
    from mgmm_jax.memory.ranking import retrain_memory

    mem, exps, _, _ = small_memory()
    scenes = [x.scene for x in exps]
    new, _ = retrain_memory(mem, scenes, steps=3, log=lambda *_: None)
    assert new.encoder.kind == "probes" and new.keys is not None
    assert new.centroids.shape[:2] == mem.centroids.shape[:2]
    np.testing.assert_array_equal(new.path_xy, mem.path_xy)  # the library is kept
    # The stored keys are the tower's keys of the stored paths.
    k, c = np.argwhere(new.cvalid)[0]
    got = tower_keys(new.keys, [new.path(k, c)], [new.lengths[k, c]])[0]
    np.testing.assert_allclose(got, new.centroids[k, c], atol=1e-4)
    back = load_memory(save_memory(new, tmp_path / "m.npz"))
    assert back.encoder == new.encoder and back.keys.as_dict() == new.keys.as_dict()
    for mode in ("paper", "learned", "check-all"):
        a = back.predict(scenes[0], k=3, retrieval=mode)
        assert a.ids.shape == (4, 4, 3)
    with pytest.raises(MgmmError, match="no training scenes"):
        retrain_memory(mem, [], steps=1)
    other = dataclasses.replace(scenes[1], bounds=np.asarray(scenes[1].bounds) + [0, 0, 1, 1])
    with pytest.raises(MgmmError, match="different bounds"):
        retrain_memory(mem, [scenes[0], other], steps=1)


def test_noise_in_place_of_the_weights_falls_to_random():
    """The shipped random-4 memory's learned ranking on held-out published instances: its
    top 8 hold a near-best path far more often than 8 random stored paths, and with noise
    of the same scale in place of its encoder's weights it does not."""
    from retrieval_recall import noisy, pair_table

    from mgmm_jax.memory.bundle import load_memory
    from mgmm_jax.memory.ranking import recall_at
    from mgmm_jax.world.published import load_published_instance

    mem = load_memory("random-4")
    assert mem.encoder.kind == "probes", "the shipped random-4 memory is not retrieval-trained"
    scenes = [load_published_instance(TEST_DATA, "random", 2, i) for i in HELD_OUT]
    cost = np.stack([pair_table(mem, mem.predict(s, k=None, retrieval="check-all"))
                     for s in scenes])
    noise = noisy(mem)

    def recall(m):
        return recall_at(np.stack([pair_table(m, m.predict(s, k=None, retrieval="paper"))
                                   for s in scenes]), cost, 8, 0.05)

    rng = np.random.default_rng(0)
    random = np.mean([recall_at(rng.random(cost.shape), cost, 8, 0.05) for _ in range(20)])
    learned, noised = recall(mem), recall(noise)
    assert learned >= 0.85 > random + 0.1
    assert noised < random + 0.15


def test_the_key_index_searching_every_list_is_exact():
    from memory_fixture import small_memory

    from mgmm_jax.memory.index import build_index
    from mgmm_jax.memory.ranking import retrain_memory

    mem, exps, _, _ = small_memory()
    new, _ = retrain_memory(mem, [x.scene for x in exps], steps=2, log=lambda *_: None)
    lists = int(new.cvalid.sum(1).min())
    full = dataclasses.replace(new, index=build_index(new.centroids, new.cvalid, lists, lists))
    for x in exps[:2]:
        a = new.predict(x.scene, k=3, retrieval="learned", candidates=3)
        b = full.predict(x.scene, k=3, retrieval="learned", candidates=3)
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_allclose(a.distances, b.distances)
    with pytest.raises(MgmmError, match="nprobe"):
        build_index(new.centroids, new.cvalid, 2, 3)
    with pytest.raises(MgmmError, match="fewer than"):
        build_index(new.centroids, new.cvalid, lists + 1, 1)
