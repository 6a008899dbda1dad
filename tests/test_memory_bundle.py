"""Memory bundles (round trip, refusals) and retrieval (`predict`)."""

from __future__ import annotations

import io
import zipfile

import jax
import numpy as np
import pytest
from memory_fixture import small_memory

import mgmm_jax as mg
from mgmm_jax.errors import MgmmError
from mgmm_jax.memory.bundle import VERSION, load_memory, save_memory
from mgmm_jax.memory.encoder import encode_pair, pair_params
from mgmm_jax.memory.raster import raster_scene
from mgmm_jax.memory.retrieval import pair_index


@pytest.fixture(scope="module")
def mem_and_file(tmp_path_factory):
    mem, exps, _data, _cfg = small_memory()
    path = save_memory(mem, tmp_path_factory.mktemp("bundle") / "random-4.npz")
    return mem, exps, path


def test_predict_matches_a_per_pair_reference(mem_and_file):
    _mem, exps, path = mem_and_file
    loaded = load_memory(path)
    scene = exps[1].scene
    pred = loaded.predict(scene, k=3, combine="mean5")
    p = len(loaded.points)
    assert pred.distances.shape == (p, p) and np.all(np.diag(pred.distances) == 0)
    assert pred.seconds > 0
    img = raster_scene(scene, loaded.raster)[None]
    for (a, b) in loaded.pairs:
        k = pair_index(a, b, p)
        lat = np.asarray(encode_pair(pair_params(loaded.params, k, loaded.encoder), img,
                                     loaded.encoder))[0]
        d = np.linalg.norm(loaded.centroids[k] - lat, axis=1)
        d[~loaded.cvalid[k]] = np.inf
        order = np.argsort(d, kind="stable")[:3]
        order = order[np.isfinite(d[order])]
        np.testing.assert_array_equal(pred.top[k][pred.top[k] >= 0][:1], order[:1])
        np.testing.assert_allclose(np.sort(d[order]), np.sort(pred.latent_distance[k][:len(order)]),
                                   rtol=1e-3, atol=1e-4)
        near5 = np.argsort(d, kind="stable")[:5]
        near5 = near5[np.isfinite(d[near5])]
        np.testing.assert_allclose(pred.distances[a, b], np.mean(loaded.lengths[k, near5]),
                                   rtol=1e-5)
        paths = pred.paths(a, b)
        assert 1 <= len(paths) <= 3
        for q in paths:
            assert np.linalg.norm(q[0] - loaded.points[a]) < 1.5
            assert np.linalg.norm(q[-1] - loaded.points[b]) < 1.5


def _blocked_reference(scene, mem, xy):
    """Check points of polyline xy on a fine pixel with an obstacle sample in its 3 x 3
    window, computed with numpy from the scene's fine occupancy."""
    from mgmm_jax.memory.raster import fine_occupancy, identity_moves, scene_geometry
    from mgmm_jax.memory.retrieval import CHECK_SPACING
    from mgmm_jax.world.polyline import resample

    geom = scene_geometry(scene, mem.raster)
    fine = mem.raster.fine
    occ = np.asarray(fine_occupancy(geom, *identity_moves(geom), fine)) > 0
    pad = np.pad(occ, 1)
    win = np.zeros_like(occ)
    for dy in range(3):
        for dx in range(3):
            win |= pad[dy:dy + fine, dx:dx + fine]
    pts = resample(xy, CHECK_SPACING)
    ij = np.clip(np.floor((pts - np.asarray(geom.origin)) * fine / float(geom.size)), 0,
                 fine - 1).astype(int)
    return int(win[ij[:, 1], ij[:, 0]].sum())


def test_verified_distances_match_a_per_pair_reference(mem_and_file):
    from mgmm_jax.memory.retrieval import CHECK_SPACING, DETOUR

    _, exps, path = mem_and_file
    loaded = load_memory(path)
    scene = exps[2].scene
    n_c = loaded.centroids.shape[1]
    pred = loaded.predict(scene, k=n_c, combine="verified", candidates=n_c)
    p = len(loaded.points)
    blocked_any = 0
    for a, b in loaded.pairs:
        k = pair_index(a, b, p)
        line = loaded.points[[a, b]]
        costs = [np.linalg.norm(line[1] - line[0])
                 + DETOUR * CHECK_SPACING * _blocked_reference(scene, loaded, line)]
        cand = {}
        for c in np.flatnonzero(loaded.cvalid[k]):
            hits = _blocked_reference(scene, loaded, loaded.path(k, c))
            blocked_any += hits > 0
            cand[int(c)] = float(loaded.lengths[k, c]) + DETOUR * CHECK_SPACING * hits
        costs.append(min(cand.values()))
        # The distance is symmetric: a path reversed is the same geometry.
        k2 = pair_index(b, a, p)
        for c in np.flatnonzero(loaded.cvalid[k2]):
            costs.append(float(loaded.lengths[k2, c]) + DETOUR * CHECK_SPACING
                         * _blocked_reference(scene, loaded, loaded.path(k2, c)))
        np.testing.assert_allclose(pred.distances[a, b], min(costs), rtol=1e-5, atol=1e-4)
        # Paths come cheapest first.
        got = [cand[int(c)] for c in pred.top[k] if c >= 0]
        assert got == sorted(got) or np.allclose(got, sorted(got), atol=1e-4)
        assert np.all((pred.clear[k][pred.top[k] >= 0] >= 0) & (pred.clear[k][pred.top[k] >= 0] <= 1))
    assert blocked_any > 0  # the scene blocks some retrieved paths: the check is exercised
    np.testing.assert_allclose(pred.distances, pred.distances.T)


def test_round_trip_keeps_everything(mem_and_file):
    mem, _exps, path = mem_and_file
    loaded = load_memory(path)
    assert loaded.cell == "random-4" and loaded.robot == "car"
    assert loaded.latent == mem.latent
    np.testing.assert_array_equal(loaded.points, mem.points)
    np.testing.assert_array_equal(loaded.cvalid, mem.cvalid)
    np.testing.assert_allclose(loaded.centroids, mem.centroids, atol=2e-3, rtol=2e-3)
    np.testing.assert_allclose(loaded.path_xy, mem.path_xy, atol=1e-3)  # uint16 steps
    a = jax.tree_util.tree_leaves(loaded.params)
    b = jax.tree_util.tree_leaves(mem.params)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=2e-3, rtol=2e-3)  # float16 storage
    assert "versions" in loaded.meta
    # mg.load_memory is the same function (lazy top-level name).
    assert mg.load_memory(path).cell == "random-4"


def _rewrite(src, dst, change):
    with np.load(src, allow_pickle=False) as z:
        arrays = {n: z[n] for n in z.files}
    change(arrays)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    dst.write_bytes(buf.getvalue())
    return dst


def test_refusals_name_the_file_and_reason(mem_and_file, tmp_path):
    _, _, path = mem_and_file
    data = path.read_bytes()
    cases = {}
    cases["missing"] = (tmp_path / "nope.npz", "no such file")
    (tmp_path / "empty.npz").write_bytes(b"")
    cases["empty"] = (tmp_path / "empty.npz", "empty")
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    cases["truncated"] = (tmp_path / "trunc.npz", "corrupted")
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0x01
    (tmp_path / "flip.npz").write_bytes(bytes(flipped))
    cases["flipped"] = (tmp_path / "flip.npz", "corrupted")
    cases["format"] = (_rewrite(path, tmp_path / "fmt.npz",
                                lambda a: a.update(format=np.array("mgmm-experiences/1"))),
                       "format")
    cases["newer"] = (_rewrite(path, tmp_path / "new.npz",
                               lambda a: a.update(version=np.array(VERSION + 1))), "newer")
    cases["unknown"] = (_rewrite(path, tmp_path / "v0.npz",
                                 lambda a: a.update(version=np.array(0))), "unknown")

    def tamper(a):
        a["lengths"] = a["lengths"] + 1.0

    cases["checksum"] = (_rewrite(path, tmp_path / "sum.npz", tamper), "checksum")
    (tmp_path / "text.npz").write_text("not a bundle")
    cases["text"] = (tmp_path / "text.npz", "corrupted")
    for name, (p, reason) in cases.items():
        with pytest.raises(MgmmError) as err:
            load_memory(p)
        msg = str(err.value)
        assert str(p) in msg and reason in msg, (name, msg)


def test_no_pickle_is_loaded(mem_and_file, tmp_path):
    _, _, path = mem_and_file
    with np.load(path, allow_pickle=False) as z:
        arrays = {n: z[n] for n in z.files}
    arrays["meta"] = np.array([{"evil": 1}], dtype=object)  # an object array is a pickle
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    bad = tmp_path / "pickle.npz"
    bad.write_bytes(buf.getvalue())
    with zipfile.ZipFile(bad) as zf:
        assert "meta.npy" in zf.namelist()
    with pytest.raises(MgmmError) as err:
        load_memory(bad)
    assert str(bad) in str(err.value)


def test_predict_refuses_another_goal_layout(mem_and_file, example_scenes):
    mem, _, _ = mem_and_file
    scene = example_scenes["maze-9-001"]
    with pytest.raises(MgmmError) as err:
        mem.predict(scene)
    msg = str(err.value)
    assert scene.name in msg and "random-4" in msg and "not a point" in msg


def test_cell_name_without_a_shipped_bundle_says_how_to_train(tmp_path, monkeypatch):
    from mgmm_jax.memory import bundle

    monkeypatch.setattr(bundle, "DATA_DIR", tmp_path)
    with pytest.raises(MgmmError) as err:
        load_memory("maze-9")
    assert "maze-9" in str(err.value) and "python -m mgmm_jax.train" in str(err.value)


@pytest.mark.slow
def test_rerank_orders_candidates_by_their_clearance(mem_and_file):
    _mem, exps, path = mem_and_file
    loaded = load_memory(path)
    scene = exps[2].scene
    plain = loaded.predict(scene, k=3)
    ranked = loaded.predict(scene, k=3, rerank=8)
    from mgmm_jax.memory.metrics import clear_share
    from mgmm_jax.world.sdf import scene_sdf

    sdf = scene_sdf(scene)
    better = 0
    for a, b in loaded.pairs:
        pr, pp = ranked.paths(a, b), plain.paths(a, b)
        assert pr and pp  # never an empty answer, even with fewer clusters than rerank
        better += clear_share(scene, pr[0], sdf=sdf) >= clear_share(scene, pp[0], sdf=sdf) - 0.05
    assert better >= 0.75 * len(loaded.pairs)


def test_pruned_memory_keeps_the_first_clusters_and_round_trips(mem_and_file, tmp_path):
    _, exps, path = mem_and_file
    mem = load_memory(path)
    n = max(mem.centroids.shape[1] // 2, 1)
    small = mem.pruned(n)
    assert small.centroids.shape[1] == n and small.meta["pruned_to"] == n
    for k in range(mem.n_pairs):
        for c in range(n):
            np.testing.assert_array_equal(small.path(k, c), mem.path(k, c))
    back = load_memory(save_memory(small, tmp_path / "small.npz"))
    np.testing.assert_array_equal(back.cvalid, mem.cvalid[:, :n])
    pred = back.predict(exps[0].scene)
    assert np.all(np.isfinite(pred.distances)) and np.all(pred.top < n)
    with pytest.raises(MgmmError):
        mem.pruned(0)


def test_choose_detour_cross_validates_on_training_environments(mem_and_file, tmp_path):
    import dataclasses

    from mgmm_jax.memory.metrics import spearman_median
    from mgmm_jax.memory.retrieval import DETOURS, choose_detour

    _, exps, path = mem_and_file
    mem = load_memory(path)
    assert len(exps) == 6 and all(x.ok.any() for x in exps)
    got = choose_detour(mem, exps, folds=3)
    assert got in DETOURS
    # Reference, one environment at a time: fold f = environments 2f, 2f+1; each is scored
    # against the library without the clusters of its fold (cluster c of pair k is the
    # c-th environment with an experience of k).
    pr = mem.pairs
    truth = np.stack([np.where(x.ok, x.length, np.nan) for x in exps])

    def score(d):
        rows = []
        for i, x in enumerate(exps):
            cvalid = mem.cvalid.copy()
            for k in range(len(pr)):
                own = [e for e in range(len(exps)) if exps[e].ok[k]]
                for c, e in enumerate(own[:cvalid.shape[1]]):
                    if e // 2 == i // 2:
                        cvalid[k, c] = False
            lib = dataclasses.replace(mem, cvalid=cvalid)
            rows.append(lib.predict(x.scene, combine="verified", detour=d).distances[pr[:, 0], pr[:, 1]])
        return spearman_median(np.stack(rows), truth)

    scores = {d: score(d) for d in DETOURS}
    assert scores[got] == pytest.approx(max(scores.values()))
    assert got == min(d for d in DETOURS if scores[d] >= scores[got] - 1e-12)  # ties: the smaller
    assert choose_detour(mem, exps, folds=4) == mem.detour  # too few environments: unchanged
    mem.detour = got
    assert load_memory(save_memory(mem, tmp_path / "d.npz")).detour == got


def test_repr_is_one_short_line_without_arrays(mem_and_file):
    _, _, path = mem_and_file
    loaded = load_memory(path)
    text = repr(loaded)
    n = int(loaded.cvalid.sum(axis=1).min())
    assert text.startswith(f"Memory(cell='random-4', robot='car', points=4, pairs=12, "
                           f"paths_per_pair={n}")
    assert f"combine={loaded.combine!r}, detour={loaded.detour:g})" in text
    assert len(text) <= 300 and "\n" not in text and "array" not in text
    shipped = repr(load_memory("storage-16"))
    assert len(shipped) <= 300 and "pairs=240" in shipped


def _strings(x):
    if isinstance(x, dict):
        for k, v in x.items():
            yield k
            yield from _strings(v)
    elif isinstance(x, list):
        for v in x:
            yield from _strings(v)
    elif isinstance(x, str):
        yield x


def test_shipped_bundles_hold_no_folder_of_the_machine_they_were_made_on():
    import json
    import re
    from pathlib import Path

    from mgmm_jax.memory.bundle import DATA_DIR

    bundles = sorted(DATA_DIR.glob("*.npz"))
    assert len(bundles) == 12
    home = re.compile(r"(^|[\s'\"(=])(/|~|[A-Za-z]:[\\/])|/home/|/root/|/Users/|\\Users\\")
    for path in bundles:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
        bad = [s for s in _strings(meta) if home.search(s) or Path(s).is_absolute()]
        assert bad == [], f"{path.name}: {bad}"


def test_a_version_1_bundle_still_loads(mem_and_file, tmp_path):
    mem, _, path = mem_and_file
    from mgmm_jax.memory.bundle import _digest

    def to_v1(a):
        a["version"] = np.array(1)
        a["checksum"] = np.array(_digest(a))

    old = load_memory(_rewrite(path, tmp_path / "v1.npz", to_v1))
    assert old.keys is None
    np.testing.assert_array_equal(old.centroids, load_memory(path).centroids)
