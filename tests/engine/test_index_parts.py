"""Offline index parts on hand-made data: co-visibility, spectral clusters, v_NN, cache."""

import json
from dataclasses import replace

import cv2
import numpy as np

from cwloc import cache
from cwloc.cw.back_matching import back_matching
from cwloc.cw.clustering import covisibility, spectral_clusters
from cwloc.cw.index import LocIndex, csr, exact_nearest
from cwloc.nn import best_per, gather, query_tree
from cwloc.params import LocalizeParams


def test_covisibility_counts_shared_points():
    # point 0: images 0,1; point 1: images 0,1,2; point 2: images 2,3 (seen twice by 3)
    view_point = np.array([0, 0, 1, 1, 1, 2, 2, 2])
    view_image = np.array([0, 1, 0, 1, 2, 2, 3, 3])
    s = covisibility(view_point, view_image, 4)
    expected = np.array([[0, 2, 1, 0], [2, 0, 1, 0], [1, 1, 0, 1], [0, 0, 1, 0]])
    np.testing.assert_array_equal(s, expected)


def test_spectral_clusters_recover_blocks():
    rng = np.random.default_rng(0)
    blocks = np.repeat(np.arange(4), [5, 7, 6, 4])
    same = blocks[:, None] == blocks[None, :]
    s = np.where(same, rng.uniform(20, 40, same.shape), rng.uniform(0, 1, same.shape))
    s = np.triu(s, 1) + np.triu(s, 1).T
    labels = spectral_clusters(s.astype(np.float32), 4)
    # each block maps to exactly one cluster and vice versa
    pairs = set(zip(blocks.tolist(), labels.tolist(), strict=True))
    assert len(pairs) == 4 and len({b for b, _ in pairs}) == 4 and len({c for _, c in pairs}) == 4
    np.testing.assert_array_equal(spectral_clusters(s, 1), 0)
    np.testing.assert_array_equal(spectral_clusters(s, 100), np.arange(len(s)))


def test_exact_nearest_skips_excluded_point():
    db = np.array([[0.0, 0], [0.1, 0], [1, 0], [5, 0]], dtype=np.float32)
    pts = np.array([7, 7, 8, 9])
    d, arg = exact_nearest(db[:1], db, pts, exclude=np.array([7]))
    assert arg[0] == 2 and np.isclose(d[0], 1.0)
    d, arg = exact_nearest(db[:1], db, pts)
    assert arg[0] == 0 and d[0] == 0


def test_csr_and_gather():
    values, starts = csr(np.array([2, 0, 2, 1]), np.array([10, 11, 12, 13]), 3)
    np.testing.assert_array_equal(values, [11, 13, 10, 12])
    np.testing.assert_array_equal(starts, [0, 1, 2, 4])
    got, owner = gather(values, starts, np.array([2, 0]))
    np.testing.assert_array_equal(got, [10, 12, 11])
    np.testing.assert_array_equal(owner, [0, 0, 1])


def test_best_per_keeps_closest_per_feature_then_point():
    f, p, d = best_per(
        np.array([0, 0, 1, 2]), np.array([5, 6, 5, 7]), np.array([3.0, 1.0, 0.5, 2.0])
    )
    assert sorted(zip(f.tolist(), p.tolist(), strict=True)) == [(0, 6), (1, 5), (2, 7)]


class _TinyIndex:
    """Enough of LocIndex for back matching: 3 clusters; cluster 1 shares points with 2."""

    def __init__(self, rng):
        self.point_desc = rng.normal(size=(30, 16)).astype(np.float32) * 10
        view_point = np.r_[np.arange(0, 15), np.arange(10, 25), np.arange(25, 30)]
        view_cluster = np.r_[np.zeros(15), np.ones(15), np.full(5, 2)].astype(np.int32)
        self.descriptors = self.point_desc[view_point]
        self.model = type("M", (), {"view_point": view_point})()
        self.cluster_views, self.cluster_start = csr(view_cluster, np.arange(len(view_point)), 3)
        pc = np.unique(np.stack([view_point, view_cluster], 1), axis=0)
        self.point_clusters, self.point_cluster_start = csr(pc[:, 0], pc[:, 1], 30)
        self.point_image_start = np.arange(31)  # every point seen by one image
        self.point_repeated = np.zeros(30, dtype=bool)
        self._priority = {}

    views_of_cluster = LocIndex.views_of_cluster
    views_by_priority = LocIndex.views_by_priority


def test_back_matching_visits_by_votes_and_propagates():
    rng = np.random.default_rng(1)
    index = _TinyIndex(rng)
    query = index.point_desc[:25] + rng.normal(scale=0.05, size=(25, 16)).astype(np.float32)
    votes = np.array([5.0, 0.0, 1.0])
    p = LocalizeParams(tau=0.7, n_b=100, max_clusters=2, min_cluster_matches=12,
                       back_checks=64, back_trees=4, rival_clusters=0)  # fmt: skip
    # cluster 0 matches its 15 points (≥ 12) and votes for cluster 1 (shares points 10–14)
    got = back_matching(index, query, votes, p)
    assert got.visited == [0, 1]
    assert got.votes[1] == 5  # points 10..14 seen by cluster 1
    assert set(got.point.tolist()) == set(range(25))
    assert np.array_equal(got.feature, got.point)  # feature i is point i
    # N_B stops the visits early
    got = back_matching(index, query, votes, replace(p, n_b=10, max_clusters=3))
    assert got.visited == [0]


def test_cache_entry_is_atomic_and_corruption_is_rebuilt(tmp_path):
    folder = tmp_path / "index" / "abc"

    def writer(f):
        np.save(f / "x.npy", np.arange(5))

    cache.store_entry(folder, writer, {"key": "abc"})
    assert json.loads((folder / "meta.json").read_text())["key"] == "abc"
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")]
    loaded = cache.load_entry(folder, lambda f: np.load(f / "x.npy", allow_pickle=False))
    np.testing.assert_array_equal(loaded, np.arange(5))
    (folder / "x.npy").write_bytes(b"garbage")
    assert cache.load_entry(folder, lambda f: np.load(f / "x.npy", allow_pickle=False)) is None
    assert not folder.exists()  # a corrupt entry is removed, never trusted

    def failing(f):
        writer(f)
        raise KeyboardInterrupt  # a killed build

    try:
        cache.store_entry(folder, failing, {})
    except KeyboardInterrupt:
        pass
    assert not folder.exists() and not list(folder.parent.iterdir())


def test_content_key_follows_content(tmp_path):
    a = tmp_path / "a.bin"
    a.write_bytes(b"one")
    k1 = cache.content_key([a], {"p": 1}, tmp_path)
    assert cache.content_key([a], {"p": 1}, tmp_path) == k1
    assert cache.content_key([a], {"p": 2}, tmp_path) != k1
    a.write_bytes(b"two")
    assert cache.content_key([a], {"p": 1}, tmp_path) != k1


def test_forward_matching_keeps_what_one_at_a_time_would():
    """Alg. 1 searches random features one by one until N_F pass; the batched search keeps
    exactly those, and searches at most a batch's margin more."""
    from cwloc.cw.forward import forward_matching
    from cwloc.cw.ratio_tests import k_ratio

    rng = np.random.default_rng(3)
    db = rng.normal(size=(3000, 16)).astype(np.float32)
    query = np.r_[db[:150] + rng.normal(scale=0.05, size=(150, 16)),
                  rng.normal(size=(450, 16))].astype(np.float32)  # fmt: skip
    cv2.setRNGSeed(0)
    flann = cv2.flann_Index(db, {"algorithm": 1, "trees": 4})
    index = type("Index", (), {"descriptors": db, "flann": flann})()
    for n_f, seed in ((40, 0), (100, 1), (149, 2)):
        got = forward_matching(index, query, LocalizeParams(n_f=n_f, checks=64, seed=seed))
        order, kept = np.random.default_rng(seed).permutation(len(query)), []
        for i in order:
            v, d2 = index.flann.knnSearch(query[i : i + 1], 6, params={"checks": 64})
            if k_ratio(np.sqrt(np.maximum(d2, 0)), 0.7)[0]:
                kept.append(i)
            if len(kept) == n_f:
                break
        assert got.features.tolist() == kept
        assert got.nn_queries >= list(order).index(kept[-1]) + 1


def test_match_cluster_stops_at_the_budget_and_rivals_give_up():
    """N_B counted as matches come: a budget of 5 new features stops after the first chunk
    that brings them; a rival cluster is searched RIVAL_GIVE_UP views per needed match."""
    from cwloc.cw.back_matching import CHUNK, RIVAL_GIVE_UP, match_cluster

    rng = np.random.default_rng(2)
    n = 3 * CHUNK
    index = _TinyIndex(rng)
    index.point_desc = rng.normal(size=(n, 16)).astype(np.float32) * 10
    index.descriptors = index.point_desc
    index.model = type("M", (), {"view_point": np.arange(n)})()
    index.cluster_views, index.cluster_start = csr(np.zeros(n, np.int32), np.arange(n), 1)
    index.point_image_start = np.arange(n + 1)
    index.point_repeated = np.zeros(n, dtype=bool)
    query = index.point_desc + rng.normal(scale=0.05, size=(n, 16)).astype(np.float32)
    tree = query_tree(query, 0)
    p = LocalizeParams(tau=0.7, back_checks=64)
    f, _, _, searched = match_cluster(index, tree, 0, p)
    assert searched == n and len(f) > n // 2  # no budget: the whole cluster
    f, _, _, searched = match_cluster(index, tree, 0, p, needed=5)
    assert searched == CHUNK and len(f) >= 5
    matched = np.zeros(n, dtype=bool)
    matched[f] = True  # the same features again are not new: the next chunk is searched
    _, _, _, searched = match_cluster(index, tree, 0, p, needed=1, matched=matched)
    assert searched == 2 * CHUNK
    _, _, _, searched = match_cluster(index, tree, 0, p, needed=3, rival=True)
    assert searched == min(RIVAL_GIVE_UP * 3, CHUNK)
