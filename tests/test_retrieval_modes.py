"""The memory's three retrieval modes (`Memory.predict(retrieval=...)`, `MgmmConfig.retrieval`):
"paper" checks nothing in the scene and averages the top 5 lengths, "check-all" checks every
stored path without the encoder (and without importing Flax), "learned" checks the encoder's
candidates; `Prediction.ids` / `scores`; MGMM plans with each.

The memory is the small random-4 memory of tests/memory_fixture.py (6 environments, a few
clusters per pair) and, for the ranking against the older kernel and the unchanged plan, the
shipped random-4 bundle (100 clusters per pair).
"""

from __future__ import annotations

import dataclasses
import hashlib
import subprocess
import sys

import numpy as np
import pytest
from conftest import EXAMPLES, ROOT
from memory_fixture import small_memory

import mgmm_jax as mg
from mgmm_jax.errors import MgmmError
from mgmm_jax.memory import retrieval
from mgmm_jax.memory.bundle import load_memory
from mgmm_jax.memory.guide import map_config, map_prediction, motion_map
from mgmm_jax.memory.raster import scene_geometry
from mgmm_jax.memory.retrieval import LEARNED_CANDIDATES, RETRIEVALS, pair_index
from mgmm_jax.planners import MgmmConfig
from mgmm_jax.settings import apply_settings
from mgmm_jax.world.published import load_published_instance
from mgmm_jax.world.sdf import scene_sdf

RANDOM4 = EXAMPLES / "random-4-000.json"
# MGMM's plan of random-4-000 (shipped random-4 memory, car, seed 0) on 9050cff, before the
# retrieval modes: its states' sha256, goal order and length.
BEFORE_SHA = "5d4f91654f4d4776acc81064b3690f98e39e702a22111dfd518a8761c4332f9c"
BEFORE_ORDER, BEFORE_LENGTH = [1, 0, 2], 86.61206167213733


@pytest.fixture(scope="module")
def memory():
    return small_memory()[0]


@pytest.fixture(scope="module")
def scenes():
    return [mg.load_scene(RANDOM4), small_memory()[1][2].scene]


@pytest.fixture(scope="module")
def shipped(published_root):
    return load_memory("random-4"), load_published_instance(published_root, "random", 2, 0)


def _per_pair(pred, a) -> np.ndarray:
    """a[P,P,k] -> [K,k] in `cell_pairs` order."""
    pr = pred.memory.pairs
    return a[pr[:, 0], pr[:, 1]]


def _old_verified(mem, scene):
    """The check of every cluster as "verified" ranked it before the retrieval modes
    (`ranked_kernel` with every cluster a candidate: cost, ties by latent distance):
    (ids i64[K,C], cost f64[K,C], latent distance f64[K,C])."""
    n_c = mem.centroids.shape[1]
    params, cents, cvalid = mem._dev()
    pts, owner, counts, line, lmask, lens, _ = mem._checks()
    idx, dist, _clear, cost, _ = retrieval.ranked_kernel(
        params, scene_geometry(scene, mem.raster), cents, cvalid, lens, pts, owner, counts,
        line, lmask, np.float32(mem.detour), mem.encoder, mem.raster, n_c, n_c, True, 1)
    dist = np.asarray(dist, np.float64)
    return np.where(np.isfinite(dist), np.asarray(idx), -1), np.asarray(cost, np.float64), dist


def _same_ranking_up_to_near_ties(ids, cost, ref_ids, ref_cost, tol):
    """Both rankings hold the same clusters at the same costs, position by position, and
    differ only where two costs lie within `tol` m of each other (an order the older key,
    cost + 1e-4 x latent distance, may swap)."""
    np.testing.assert_array_equal(np.sort(ids, axis=1), np.sort(ref_ids, axis=1))
    real = ids >= 0
    np.testing.assert_allclose(cost[real], ref_cost[real], rtol=0, atol=tol)
    swapped = (ids != ref_ids) & real
    assert np.all(np.abs(cost[swapped] - ref_cost[swapped]) <= tol)


def _ascending(scores, tol: float = 0.0) -> bool:
    """Whether every row of f64[K,k] (inf: padding, last) is ascending (to within `tol`)."""
    s = np.where(np.isfinite(scores), scores, 1e30)
    return bool(np.all(np.diff(s, axis=1) >= -tol))


def test_paper_checks_nothing_in_the_scene(memory, scenes, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("an occupancy check ran in retrieval 'paper'")

    for name in ("check_all_kernel", "ranked_kernel", "_cluster_hits", "_scene_window"):
        monkeypatch.setattr(retrieval, name, refuse)
    for scene in scenes:
        pred = memory.predict(scene, k=5, retrieval="paper")
        assert pred.retrieval == "paper" and pred.combine == "mean5"
        assert np.all(np.isnan(pred.clear))  # nothing checked
        ids, scores = _per_pair(pred, pred.ids), _per_pair(pred, pred.scores)
        np.testing.assert_array_equal(ids, pred.top)
        np.testing.assert_array_equal(scores, pred.latent_distance)  # ranked by latent distance
        assert _ascending(scores)
        # the distances: the mean of the 5 nearest clusters' lengths (the seed's C++)
        for (a, b), row in zip(memory.pairs, ids):
            near = row[row >= 0][:5]
            k = pair_index(a, b, len(memory.points))
            np.testing.assert_allclose(pred.distances[a, b], memory.lengths[k, near].mean(),
                                       rtol=1e-6)
        # fewer paths asked, the same distances (5 nearest read either way)
        np.testing.assert_array_equal(memory.predict(scene, k=1, retrieval="paper").distances,
                                      pred.distances)
        top1 = memory.predict(scene, k=5, retrieval="paper", combine="top1")
        np.testing.assert_array_equal(top1.ids, pred.ids)
        pr = memory.pairs
        np.testing.assert_allclose(top1.distances[pr[:, 0], pr[:, 1]],
                                   memory.lengths[np.arange(len(ids)), ids[:, 0]], rtol=1e-6)


def test_check_all_ranks_as_the_older_verified_without_the_encoder(shipped, monkeypatch):
    mem, scene = shipped
    n_c = mem.centroids.shape[1]
    ref_ids, ref_cost, ref_dist = _old_verified(mem, scene)
    before = mem.predict(scene, k=5, combine="verified", retrieval="learned", candidates=n_c)

    def refuse(*args, **kwargs):
        raise AssertionError("the encoder ran in retrieval 'check-all'")

    monkeypatch.setattr(retrieval, "_latent_distances", refuse)
    pred = mem.predict(scene, k=None, retrieval="check-all")
    assert pred.retrieval == "check-all" and pred.combine == mem.combine
    assert np.all(np.isnan(pred.latent_distance))
    ids, cost = _per_pair(pred, pred.ids), _per_pair(pred, pred.scores)
    assert ids.shape == (mem.n_pairs, n_c) and _ascending(cost)  # cheapest first
    # The older key broke near ties by 1e-4 x the latent distance.
    tol = 1e-4 * float(np.nanmax(np.where(np.isfinite(ref_dist), ref_dist, np.nan))) + 1e-5
    _same_ranking_up_to_near_ties(ids, cost, ref_ids, ref_cost, tol)
    five = mem.predict(scene, k=5, retrieval="check-all", combine="verified")
    np.testing.assert_array_equal(five.ids, pred.ids[..., :5])
    np.testing.assert_allclose(five.distances, before.distances, rtol=0, atol=tol)
    # without `retrieval`, "verified" is "check-all"
    legacy = mem.predict(scene, k=5, combine="verified")
    assert legacy.retrieval == "check-all"
    np.testing.assert_array_equal(legacy.ids, five.ids)
    np.testing.assert_array_equal(legacy.distances, five.distances)


def test_learned_checks_only_the_encoders_candidates(memory, shipped, scenes):
    mem, scene = shipped
    n_c = mem.centroids.shape[1]
    every = mem.predict(scene, k=None, retrieval="check-all")
    tol = 1e-3
    # every cluster a candidate: the ranking of "check-all" (ties apart)
    full = mem.predict(scene, k=None, retrieval="learned", candidates=n_c)
    assert full.retrieval == "learned"
    _same_ranking_up_to_near_ties(_per_pair(full, full.ids), _per_pair(full, full.scores),
                                  _per_pair(every, every.ids), _per_pair(every, every.scores),
                                  tol)
    # C candidates: the C nearest in latent space, ranked by their check cost
    for cands in (3, None):
        c = LEARNED_CANDIDATES if cands is None else cands
        got = mem.predict(scene, k=None, retrieval="learned", candidates=cands)
        near = _per_pair(got, mem.predict(scene, k=c, retrieval="paper").ids)
        ids, cost = _per_pair(got, got.ids), _per_pair(got, got.scores)
        assert np.all((ids[:, c:] == -1) & np.isinf(cost[:, c:]))
        np.testing.assert_array_equal(np.sort(ids[:, :c], axis=1), np.sort(near, axis=1))
        assert _ascending(cost, tol)  # ties within tol by latent distance
        # the same costs as "check-all" gives those clusters
        ref = {(k, int(i)): s for k, (row, srow) in
               enumerate(zip(_per_pair(every, every.ids), _per_pair(every, every.scores)))
               for i, s in zip(row, srow)}
        np.testing.assert_array_equal(cost[:, :c],
                                      [[ref[(k, int(i))] for i in row[:c]]
                                       for k, row in enumerate(ids)])
    # on the small memory too (ties there are exact: paths of several environments alike)
    for s in scenes:
        a = memory.predict(s, k=None, retrieval="check-all")
        b = memory.predict(s, k=None, retrieval="learned", candidates=memory.centroids.shape[1])
        _same_ranking_up_to_near_ties(_per_pair(b, b.ids), _per_pair(b, b.scores),
                                      _per_pair(a, a.ids), _per_pair(a, a.scores), tol)


@pytest.mark.parametrize("mode", RETRIEVALS)
def test_ids_and_scores_by_point_pair(memory, scenes, mode):
    scene = scenes[1]
    p, n_c = len(memory.points), memory.centroids.shape[1]
    per = memory.cvalid.sum(axis=1)
    for k in (2, n_c + 3, None):
        pred = memory.predict(scene, k=k, retrieval=mode)
        width = n_c if k is None else k
        assert pred.ids.shape == pred.scores.shape == (p, p, width)
        assert pred.ids.dtype.kind == "i" and pred.top.shape == (memory.n_pairs, width)
        diag = np.arange(p)
        assert np.all(pred.ids[diag, diag] == -1) and np.all(np.isinf(pred.scores[diag, diag]))
        ids, scores = _per_pair(pred, pred.ids), _per_pair(pred, pred.scores)
        np.testing.assert_array_equal(ids, pred.top)
        pad = ids < 0
        assert np.all(np.isinf(scores[pad])) and np.all(np.isfinite(scores[~pad]))
        # -1 only where a pair has fewer (real) clusters, and after them
        returned = LEARNED_CANDIDATES if (mode, k) == ("learned", None) else width
        np.testing.assert_array_equal((~pad).sum(axis=1), np.minimum(per, returned))
        assert np.all(np.diff(pad.astype(int), axis=1) >= 0)
        assert _ascending(scores, 1e-3 if mode == "learned" else 0.0)
        assert np.all(memory.cvalid[np.arange(len(ids))[:, None], np.maximum(ids, 0)] | pad)
        for a, b in [(0, 1), (3, 2)]:
            kk = pair_index(a, b, p)
            paths = pred.paths(a, b)
            want = [memory.path(kk, int(c)) for c in pred.ids[a, b] if c >= 0]
            assert len(paths) == len(want) and all(np.array_equal(x, y)
                                                   for x, y in zip(paths, want))


def test_refusals(memory, scenes):
    scene = scenes[0]
    with pytest.raises(MgmmError, match="paper, check-all, learned"):
        memory.predict(scene, retrieval="exact")
    with pytest.raises(MgmmError, match="checks nothing"):
        memory.predict(scene, retrieval="paper", combine="verified")
    with pytest.raises(MgmmError, match="candidates"):
        memory.predict(scene, retrieval="check-all", candidates=4)
    with pytest.raises(MgmmError, match="rerank"):
        memory.predict(scene, retrieval="learned", rerank=8)
    with pytest.raises(MgmmError, match="k must be"):
        memory.predict(scene, k=0, retrieval="paper")
    with pytest.raises(MgmmError, match="paper, check-all, learned"):
        MgmmConfig(retrieval="verified")
    with pytest.raises(MgmmError, match="candidates"):
        MgmmConfig(candidates=0)
    assert MgmmConfig().retrieval == "learned"
    assert apply_settings(MgmmConfig(), ["retrieval=paper"]).retrieval == "paper"
    with pytest.raises(MgmmError, match=r"setting retrieval='best'.*paper, check-all, learned"):
        apply_settings(MgmmConfig(), ["retrieval=best"])
    with pytest.raises(MgmmError, match=r"setting map\.costs='x'"):
        apply_settings(MgmmConfig(), ["map.costs=x"])


def test_paper_map_samples_the_top1_and_its_tours_run_on_the_prediction(memory, scenes):
    scene = scenes[0]
    cfg = map_config(MgmmConfig().map, "paper")
    assert (cfg.paths, cfg.costs) == (1, "predicted")
    assert map_config(MgmmConfig().map, "check-all") == MgmmConfig().map
    pred = map_prediction(scene, memory, 5, "paper")
    assert pred.retrieval == "paper" and pred.combine == "mean5"
    robot = mg.make_robot("car")
    mmap = motion_map(scene, scene_sdf(scene), robot, pred, np.random.default_rng(0), cfg)
    order = mmap.order
    np.testing.assert_array_equal(mmap.costs, pred.distances[np.ix_(order[1:], order[1:])])
    np.testing.assert_array_equal(mmap.start_costs, pred.distances[order[0], order[1:]])
    # sampled around the top-1 only: the default map around a prediction of one path per pair
    one = dataclasses.replace(pred, top=pred.top[:, :1])
    again = motion_map(scene, scene_sdf(scene), robot, one, np.random.default_rng(0),
                       MgmmConfig().map)
    np.testing.assert_array_equal(again.roadmap.xy, mmap.roadmap.xy)
    # the check modes' maps keep their own distances
    checked = motion_map(scene, scene_sdf(scene), robot, map_prediction(scene, memory, 5),
                         np.random.default_rng(0), MgmmConfig().map)
    assert not np.array_equal(checked.costs, mmap.costs)


@pytest.mark.parametrize("mode", RETRIEVALS)
def test_mgmm_plans_with_each_mode(memory, scenes, mode):
    """Solved and verified, with the retrieval's kernels compiled before the clock."""
    sol = mg.plan(scenes[0], "car", "mgmm", seed=1, time_limit=30.0,
                  config=MgmmConfig(retrieval=mode), memory=memory)
    assert sol.solved, sol.reason
    assert sol.stats["memory_retrieval"] == mode
    assert sol.stats["compiles_in_clock"] == 0


def test_mgmm_check_all_plan_is_unchanged(shipped):
    """check-all plans random-4-000 as MGMM did on 9050cff, bit for bit (its library and
    detour are the same; it reads no encoder), and as "learned" with every cluster a
    candidate does; the default is "learned"."""
    mem, _ = shipped
    scene = mg.load_scene(RANDOM4)
    sol = mg.plan(scene, "car", "mgmm", seed=0, time_limit=30.0, memory=mem,
                  config=MgmmConfig(retrieval="check-all"))
    assert sol.solved and sol.stats["memory_retrieval"] == "check-all"
    assert hashlib.sha256(np.ascontiguousarray(sol.states).tobytes()).hexdigest() == BEFORE_SHA
    assert sol.goal_order == BEFORE_ORDER and sol.length == BEFORE_LENGTH
    old = mg.plan(scene, "car", "mgmm", seed=0, time_limit=30.0, memory=mem,
                  config=MgmmConfig(retrieval="learned", candidates=mem.centroids.shape[1]))
    np.testing.assert_array_equal(old.states, sol.states)
    default = mg.plan(scene, "car", "mgmm", seed=0, time_limit=30.0, memory=mem)
    assert default.solved and default.stats["memory_retrieval"] == "learned"


def test_check_all_plans_without_flax():
    """check-all runs no encoder; the shipped memories' probe encoder is pure JAX, so the
    default ("learned") imports no Flax either."""
    code = (
        "import sys\n"
        "import mgmm_jax as mg\n"
        "from mgmm_jax.planners import MgmmConfig\n"
        f"scene = mg.load_scene({str(RANDOM4)!r})\n"
        "for cfg in (MgmmConfig(retrieval='check-all'), MgmmConfig()):\n"
        "    sol = mg.plan(scene, 'car', 'mgmm', seed=0, time_limit=30.0, config=cfg)\n"
        "    assert sol.solved, sol.reason\n"
        "loaded = [m for m in sys.modules if m.split('.')[0] in ('flax', 'optax')\n"
        "          or m == 'mgmm_jax.memory.encoder']\n"
        "assert 'flax' not in sys.modules, loaded\n"
        "assert not loaded, loaded\n"
        "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok")
