"""The motion tree's storage: chains appended in one call, growth by doubling."""

import numpy as np

from mgmm_jax.planning.tree import MotionTree


def test_add_chains_links_each_chain_to_its_parent_and_grows():
    rng = np.random.default_rng(0)
    tree = MotionTree(np.zeros(5), root_reached=0b1, capacity=4)
    B, K = 6, 7
    for _ in range(3):  # grows past the capacity of 4 several times
        parents = rng.integers(tree.size, size=B)
        states = rng.normal(size=(B, K + 1, 5)).astype(np.float32)
        states[:, 0] = tree.states[parents]
        controls = rng.normal(size=(B, K, 2)).astype(np.float32)
        dts = np.full((B, K), 0.1, np.float32)
        steps = rng.integers(0, K + 1, size=B)
        steps[0] = 0  # an extension that moved not at all adds nothing
        masks = rng.integers(0, 8, size=(B, K))
        size0 = tree.size
        ids = tree.add_chains(parents, states, controls, dts, steps, masks)
        assert tree.size == size0 + steps.sum()
        live = np.arange(K)[None, :] < steps[:, None]
        assert np.all((ids >= 0) == live)
        np.testing.assert_array_equal(np.sort(ids[live]), np.arange(size0, tree.size))
        for b in range(B):
            for k in range(steps[b]):
                node = ids[b, k]
                want_parent = parents[b] if k == 0 else ids[b, k - 1]
                assert tree.parent[node] == want_parent
                np.testing.assert_array_equal(tree.states[node], states[b, k + 1])
                np.testing.assert_array_equal(tree.control[node], controls[b, k])
                assert tree.dt[node] == dts[b, k] and tree.reached[node] == masks[b, k]
    assert tree.capacity >= tree.size and tree.capacity % 4 == 0
    # every chain reads back to the root through the parents, root first
    idx, states, controls, dt = tree.path_to(tree.size - 1)
    assert idx[0] == 0 and idx[-1] == tree.size - 1 and len(controls) == len(idx) - 1
    assert np.all(tree.parent[idx[1:]] == idx[:-1])
