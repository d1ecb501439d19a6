"""Li, Snavely & Huttenlocher (ECCV 2010): greedy K-cover, prioritized point-to-feature
matching (Algorithm 1) and its variants, on hand-made visibility graphs and end to end."""

import json
from fractions import Fraction

import numpy as np
import pytest

from cwloc.cw.index import csr
from cwloc.localizer import WEAK_MIN_DISTINCT, Localizer
from cwloc.methods import METHODS
from cwloc.model.camera import pose_errors
from cwloc.p2f.kcover import KIND, greedy_kcover, image_coverage
from cwloc.p2f.matching import P2F_VARIANTS, f2p_matching, prioritized_p2f
from cwloc.p2f.model_points import VIEWS_KIND, cover_of, index_for, make_point_set, point_set
from cwloc.params import P2F_METHODS, IndexParams, LocalizeParams

MAX_CENTER_ERROR = 0.05  # as tests/test_localize_e2e.py
MAX_ROTATION_ERROR = 0.2


def graph(lists: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Visibility CSR from each point's list of images."""
    values = np.array([i for seen in lists for i in seen], dtype=np.int32)
    starts = np.concatenate([[0], np.cumsum([len(seen) for seen in lists])]).astype(np.int64)
    return values, starts


def random_graph(rng, num_points: int, num_images: int) -> list[list[int]]:
    lists = []
    for _ in range(num_points):
        size = int(rng.integers(1, min(6, num_images) + 1))
        lists.append(sorted(rng.choice(num_images, size, replace=False).tolist()))
    return lists


def slow_kcover(lists: list[list[int]], num_images: int, k: int, cap: int = 0) -> list[int]:
    """The greedy rule written out: every step recomputes every point's gain."""
    cover, taken = [0] * num_images, []
    while cap == 0 or len(taken) < cap:
        gains = [-1 if p in taken else sum(cover[i] < k for i in seen)
                 for p, seen in enumerate(lists)]  # fmt: skip
        if max(gains, default=0) <= 0:
            break
        p = gains.index(max(gains))
        taken.append(p)
        for i in lists[p]:
            cover[i] += 1
    return taken


# --- K-cover ---------------------------------------------------------------------------


def test_kcover_hand_made_graph():
    # images 0..3; image 3 sees only points 5 and 6 (fewer than K = 3: keeps both)
    lists = [[0, 1, 2], [0, 1], [1, 2], [0], [2], [3], [3], [0, 1, 2], [1]]
    values, starts = graph(lists)
    taken = greedy_kcover(values, starts, 4, 3)
    assert taken.tolist() == [0, 7, 1, 2, 5, 6]  # gains 3, 3 (tie: lowest), 2, 1, 1, 1
    cov = image_coverage(taken, values, starts, 4)
    seen = np.bincount(values, minlength=4)
    assert (cov >= np.minimum(3, seen)).all()
    assert cov[3] == 2
    assert greedy_kcover(values, starts, 4, 3, max_points=2).tolist() == [0, 7]


@pytest.mark.parametrize("seed", range(6))
def test_kcover_equals_slow_greedy_and_covers(seed):
    rng = np.random.default_rng(seed)
    num_images = int(rng.integers(3, 12))
    lists = random_graph(rng, int(rng.integers(20, 120)), num_images)
    values, starts = graph(lists)
    seen = np.bincount(values, minlength=num_images)
    for k in (1, 2, 5, 20):
        taken = greedy_kcover(values, starts, num_images, k)
        assert taken.tolist() == slow_kcover(lists, num_images, k)
        cov = image_coverage(taken, values, starts, num_images)
        assert (cov >= np.minimum(k, seen)).all()
        assert len(set(taken.tolist())) == len(taken)
        for cap in (1, 3, 10):
            capped = greedy_kcover(values, starts, num_images, k, cap)
            assert len(capped) <= cap
            assert capped.tolist() == slow_kcover(lists, num_images, k, cap)


def test_kcover_is_fast_on_a_million_views():

    rng = np.random.default_rng(0)
    num_images, num_points = 2000, 250_000
    length = np.clip(rng.geometric(0.2, num_points) + 1, 2, 100)
    point = np.repeat(np.arange(num_points), length)
    step = np.arange(len(point)) - np.repeat(np.cumsum(length) - length, length)
    image = (np.repeat(rng.integers(0, num_images, num_points), length) + step) % num_images
    values, starts = csr(point, image.astype(np.int32), num_points)
    assert len(values) >= 1_000_000
    taken = greedy_kcover(values, starts, num_images, 100)  # a 1M-view cover runs in a test
    cov = image_coverage(taken, values, starts, num_images)
    assert (cov >= np.minimum(100, np.bincount(values, minlength=num_images))).all()


# --- Algorithm 1 on hand-made graphs ---------------------------------------------------


def points_of(lists, num_images, seeds=()):
    """A PointSet whose descriptor row j encodes j (for the fake searches below)."""
    values, starts = graph(lists)
    desc = np.zeros((len(lists), 128), np.float32)
    desc[:, 0] = np.arange(len(lists))
    return make_point_set(np.arange(len(lists)), desc, values, starts, num_images,
                          np.asarray(seeds, np.int64))  # fmt: skip


def fake_search(outcomes: dict[int, tuple[int, float, float]]):
    """Point j's two nearest features: (feature, d1², d2²) from ``outcomes``, else no match
    (feature 0, equal distances)."""
    calls: list[list[int]] = []

    def search(rows):
        ids = rows[:, 0].astype(int)
        calls.append(ids.tolist())
        idx = np.zeros((len(ids), 2), np.int32)
        d2 = np.ones((len(ids), 2), np.float32)
        for r, j in enumerate(ids):
            f, a, b = outcomes.get(j, (0, 1.0, 1.0))
            idx[r] = (f, f + 1)
            d2[r] = (a, b)
        return idx, d2

    search.calls = calls
    return search


MATCH = 0.1, 1.0  # squared distances passing λ = 0.7 (0.1 < 0.49)


def test_priorities_start_at_degree_and_seeds_go_first():
    lists = [[0], [0, 1], [0, 1, 2], [1], [2], [1, 2]]
    ps = points_of(lists, 3, seeds=[0, 3])
    search = fake_search({})
    s = LocalizeParams(p2f_matches=1, p2f_give_up=100, p2f_batch=1)
    res = prioritized_p2f(ps, search, 4, s)
    assert res.tried.tolist() == [0, 3, 2, 1, 5, 4]  # seeds, then by degree (ties: index)
    assert res.priority.tolist() == [1 + 1e6, 2, 3, 1 + 1e6, 1, 2]  # no match: unchanged
    seedless = prioritized_p2f(ps, search, 4, s, "p2f-seedless")
    assert seedless.tried.tolist() == [2, 1, 5, 0, 3, 4]


def test_a_match_raises_points_sharing_images_by_omega_over_d_i():
    # image 0 sees points 0,1,2 (d=3); image 1 sees 1,3 (d=2); image 2 sees 4 (d=1)
    lists = [[0], [0, 1], [0], [1], [2]]
    ps = points_of(lists, 3)
    assert ps.image_degree.tolist() == [3, 2, 1]
    search = fake_search({1: (7, *MATCH)})  # point 1 (the highest degree) matches feature 7
    res = prioritized_p2f(ps, search, 10, LocalizeParams(p2f_matches=5, p2f_batch=1,
                                                         p2f_give_up=100))  # fmt: skip
    assert res.tried[0] == 1 and res.feature.tolist() == [7] and res.point.tolist() == [1]
    degree = np.array([1, 2, 1, 1, 1], float)
    raised = np.array([10 / 3, 10 / 3 + 10 / 2, 10 / 3, 10 / 2, 0])
    assert np.allclose(res.priority, degree + raised)
    assert res.tried.tolist() == [1, 3, 0, 2, 4]  # 3 was raised most, then 0 and 2
    s = LocalizeParams(p2f_matches=5, p2f_omega=0.0, p2f_batch=1, p2f_give_up=100)
    static = prioritized_p2f(ps, search, 10, s)
    assert np.allclose(static.priority, degree)
    assert static.tried.tolist() == [1, 0, 2, 3, 4]


def test_updates_are_batched_and_count_from_the_next_batch():
    lists = [[0], [0, 1], [0], [1], [2]]
    ps = points_of(lists, 3)
    search = fake_search({1: (7, *MATCH)})
    prioritized_p2f(ps, search, 10, LocalizeParams(p2f_matches=5, p2f_batch=2, p2f_give_up=100))
    assert search.calls[0] == [1, 0] and search.calls[1] == [3, 2]  # 0 chosen before the raise


def test_stops_at_n_features_and_keeps_the_closest_point_per_feature():
    lists = [[0]] * 8
    outcomes = {0: (1, 0.2, 1.0), 1: (1, 0.1, 1.0), 2: (2, *MATCH), 3: (3, *MATCH),
                4: (4, *MATCH), 5: (5, *MATCH)}  # fmt: skip
    ps = points_of(lists, 1)
    p = LocalizeParams(p2f_matches=3, p2f_batch=100)
    res = prioritized_p2f(ps, fake_search(outcomes), 10, p)
    assert res.counts["matched_features"] == 3
    assert res.counts["points_tried"] == 4 and res.counts["nn_queries"] == 8  # one batch
    assert dict(zip(res.feature.tolist(), res.point.tolist(), strict=True)) == {1: 1, 2: 2, 3: 3}


def test_gives_up_after_give_up_times_n_points():
    ps = points_of([[i % 7] for i in range(100)], 7)
    search = fake_search({})
    p = LocalizeParams(p2f_matches=4, p2f_give_up=5, p2f_batch=3)
    res = prioritized_p2f(ps, search, 10, p)
    assert res.counts["points_tried"] == 20 == res.counts["nn_queries"]
    assert [len(c) for c in search.calls] == [3] * 6 + [2]
    assert len(res.feature) == 0


def slow_p2f(lists, num_images, seeds, outcomes, s: LocalizeParams, variant: str):
    """Li et al.'s Algorithm 1 written out: a full sort of the priorities before every batch."""
    use_seeds, update = P2F_VARIANTS[variant]
    omega = s.p2f_omega if update else 0.0
    m = len(lists)
    prio = [Fraction(len(x)) for x in lists]  # exact: ties are ties
    for j in seeds if use_seeds else ():
        prio[j] += Fraction(s.p2f_seed_bonus)
    d_img = np.bincount([i for x in lists for i in x], minlength=num_images)
    tried, best = [], {}
    max_tries = min(m, s.p2f_give_up * s.p2f_matches)
    while len(tried) < max_tries and len(best) < s.p2f_matches:
        todo = sorted(set(range(m)) - set(tried), key=lambda j: (-prio[j], j))
        hits = []
        for j in todo[: min(s.p2f_batch, max_tries - len(tried))]:
            tried.append(j)
            f, a, b = outcomes.get(j, (0, 1.0, 1.0))
            if a < s.p2f_ratio**2 * b:
                hits.append(j)
                if f not in best or a < best[f][1]:
                    best[f] = (j, a)
                if len(best) == s.p2f_matches:
                    break
        if len(best) < s.p2f_matches:
            for j in hits:
                for i in lists[j]:
                    for q in range(m):
                        if i in lists[q]:
                            prio[q] += Fraction(omega) / int(d_img[i])
    return tried, {f: j for f, (j, _) in best.items()}


@pytest.mark.parametrize("seed", range(8))
def test_batched_queue_equals_the_written_out_algorithm(seed):
    rng = np.random.default_rng(seed)
    num_images = int(rng.integers(2, 10))
    lists = random_graph(rng, int(rng.integers(30, 200)), num_images)
    seeds = rng.choice(len(lists), 5, replace=False).tolist()
    outcomes = {int(j): (int(rng.integers(0, 40)), float(rng.uniform(0.05, 0.4)), 1.0)
                for j in rng.choice(len(lists), len(lists) // 3, replace=False)}  # fmt: skip
    ps = points_of(lists, num_images, seeds)
    for s, variant in ((LocalizeParams(p2f_matches=15, p2f_give_up=500, p2f_batch=7), "p2f"),
                       (LocalizeParams(p2f_matches=30, p2f_give_up=2, p2f_batch=10),
                        "p2f-seedless"),
                       (LocalizeParams(p2f_matches=8, p2f_omega=0.0, p2f_batch=1), "p2f"),
                       (LocalizeParams(p2f_matches=100, p2f_batch=100), "p2f")):  # fmt: skip
        res = prioritized_p2f(ps, fake_search(outcomes), 40, s, variant)
        tried, best = slow_p2f(lists, num_images, seeds, outcomes, s, variant)
        assert res.tried.tolist() == tried
        assert dict(zip(res.feature.tolist(), res.point.tolist(), strict=True)) == best


def test_f2p_takes_the_second_neighbour_in_the_image():
    # points 0, 1, 2; features 0..3. Feature f's nearest point: f0→0, f1→0, f2→1, f3→2
    ps = points_of([[0], [0], [0]], 1)

    class Tree:
        def knnSearch(self, desc, k, params):
            nearest = np.array([[0], [0], [1], [2]], np.int32)
            d2 = np.array([[0.1], [0.3], [0.1], [0.1]], np.float32)
            return nearest, d2

    ps.__dict__["tree"] = Tree()
    # in the image: point 0's two nearest features are f0 (0.1) and f1 (0.3);
    # point 1's are f2 (0.1) and f0 (0.15): 0.1 / 0.15 fails λ² = 0.49;
    # point 2's nearest is f0 (0.05), not f3: f3's second neighbour is f0, 0.1 / 0.05 fails
    table = {0: ([0, 1], [0.1, 0.3]), 1: ([2, 0], [0.1, 0.15]), 2: ([0, 3], [0.05, 0.1])}

    def search(rows):
        ids = rows[:, 0].astype(int)
        return (np.array([table[j][0] for j in ids], np.int32),
                np.array([table[j][1] for j in ids], np.float32))  # fmt: skip

    res = f2p_matching(ps, search, np.zeros((4, 128), np.float32), LocalizeParams(checks=128))
    assert res.feature.tolist() == [0] and res.point.tolist() == [0]  # 0.1 < 0.49 · 0.3
    assert res.counts["nn_queries"] == 4 + 3


# --- registry and parameters -------------------------------------------------------------


def test_methods_and_parameters_are_registered_everywhere():
    import argparse

    from cwloc import argparams

    assert set(P2F_METHODS) <= set(METHODS)
    parser = argparse.ArgumentParser()
    argparams.add_all_params(parser)
    options = "--method p2f-static --model-points compressed --p2f-omega 5 --kcover-k 50"
    args = parser.parse_args([*options.split(), "--pose-solver", "dlt6"])
    index_params, params = argparams.params_from_args(args)
    assert params.method == "p2f-static" and params.p2f_omega == 5.0
    assert params.model_points == "compressed" and params.pose_solver == "dlt6"
    assert index_params.kcover_k == 50
    assert index_params.key() == IndexParams().key()  # covers do not re-key the index
    with pytest.raises(SystemExit):
        parser.parse_args(["--model-points", "half"])
    defaults = LocalizeParams()
    assert (defaults.p2f_ratio, defaults.p2f_omega, defaults.p2f_matches) == (0.7, 10.0, 100)
    assert (defaults.p2f_give_up, defaults.p2f_batch) == (500, 100)


# --- on the generated scene --------------------------------------------------------------


def _errors(result, scene):
    return pose_errors(result.cam_from_world, scene.gt_pose(result.name))


PLACED = ("localized", "ambiguous")  # ambiguous: a pose, with a rival place (places.py)


def _correct(result, scene) -> bool:
    """A pose within the bounds; ``ambiguous`` counts when its first candidate is right."""
    if result.status not in PLACED:
        return False
    dc, dr = _errors(result, scene)
    return dc < MAX_CENTER_ERROR and dr < MAX_ROTATION_ERROR


def test_covers_are_their_own_cache_entry(scene, localizer, tmp_path):
    import os
    from pathlib import Path

    cover = cover_of(localizer.index)
    root = Path(os.environ["CWLOC_CACHE"])
    entries = list((root / KIND).iterdir())
    assert entries and json.loads((entries[0] / "meta.json").read_text())["index"]
    assert len(cover.seeds) <= 2000 and 0 < len(cover.compressed) < localizer.model.num_points
    idx = localizer.index
    n = localizer.model.num_images
    cov = image_coverage(cover.compressed, idx.point_images, idx.point_image_start, n)
    seen = np.bincount(idx.point_images, minlength=n)
    assert (cov >= np.minimum(100, seen)).all()
    assert set(cover.compressed_seeds) <= set(cover.compressed)
    again = Localizer.open(scene.root, index_params=IndexParams(kcover_k=50))
    assert again.key == localizer.key  # same index, another cover
    assert len(cover_of(again.index).compressed) < len(cover.compressed)


def test_p2f_localizes_every_query_and_rejects_negatives(scene, localizer, intrinsics):
    for q in scene.queries:
        r = localizer.localize(q, LocalizeParams(method="p2f"), intrinsics[q.name])
        assert r.status in PLACED, r.reason
        dc, dr = _errors(r, scene)
        assert dc < MAX_CENTER_ERROR and dr < MAX_ROTATION_ERROR, (q.name, dc, dr)
        assert r.num_inliers >= 12
        assert r.counts["matched_features"] == 100
        assert r.counts["points_tried"] <= r.counts["nn_queries"]
    for q in scene.negatives:
        r = localizer.localize(q, LocalizeParams(method="p2f"))
        assert r.status == "not_localized", (q.name, r.num_inliers)
        assert r.counts["points_tried"] == localizer.model.num_points  # < 500 · N here


@pytest.mark.parametrize("method", ["p2f-seedless", "p2f-static", "p2f-basic", "f2p"])
def test_variants_reject_negatives(scene, localizer, method):
    """(Every query, every method: test_localize_e2e.py::test_every_method_localizes_...)"""
    params = LocalizeParams(method=method)
    for q in scene.negatives:
        assert localizer.localize(q, params).status == "not_localized"


def test_combined_falls_back_to_f2p_when_the_p2f_pose_fails(scene, localizer, intrinsics):
    """p2f stopped at fewer matches than a weak pose's distinct inliers (6 would become a
    place-checked hypothesis on a build where all 6 are right): no p2f pose on any build."""
    q, n = scene.queries[0], WEAK_MIN_DISTINCT - 1
    few = LocalizeParams(method="p2f", p2f_matches=n, rival_clusters=0)
    p2f_only = localizer.localize(q, few, intrinsics[q.name])
    assert p2f_only.status == "not_localized"
    params = LocalizeParams(method="combined", p2f_matches=n, rival_clusters=0)
    r = localizer.localize(q, params, intrinsics[q.name])
    assert r.counts["f2p_used"] == 1 and r.counts["p2f_matched_features"] == n
    assert _correct(r, scene)
    r = localizer.localize(q, LocalizeParams(method="combined"), intrinsics[q.name])
    assert "f2p_used" not in r.counts and _correct(r, scene)


def test_dlt6_pose_solver(scene, localizer, intrinsics):
    for q in scene.queries[:3]:
        r = localizer.localize(q, LocalizeParams(method="p2f", pose_solver="dlt6"),
                               intrinsics[q.name])  # fmt: skip
        assert _correct(r, scene), (q.name, r.status, r.reason)
    q = scene.queries[0]
    r = localizer.localize(q, LocalizeParams(method="p2f", pose_solver="dlt6",
                                             focal_mode="estimate"))  # fmt: skip
    assert r.localized and abs(r.intrinsics.fx / scene.spec.focal - 1) < 0.01


def test_compressed_model_for_cw(scene, localizer, intrinsics):
    params = LocalizeParams(model_points="compressed", coarse_image_size=0)  # one full pass
    sub = index_for(localizer.index, params)
    cover = cover_of(localizer.index)
    assert set(np.unique(sub.model.view_point)) == set(cover.compressed.tolist())
    assert len(sub.descriptors) == len(sub.model.view_point) < localizer.model.num_views
    assert sub.cluster_start[-1] == len(sub.descriptors)
    assert index_for(localizer.index, LocalizeParams()) is localizer.index
    assert index_for(localizer.index, params) is sub  # built once per index
    results = [localizer.localize(q, params, intrinsics[q.name]) for q in scene.queries]
    # K = 100 keeps 710 of the 20k points of this 36-image street; still every query is
    # localized at its place (measured, seeds 0-4: 6/6, centre error ≤ 0.013 m; with the
    # poses refined on the guided matches, 03f5c49: 6/6 on three builds of seed 0, ≤ 0.0042
    # m, and K = 500 ≤ 0.0044 m)
    assert all(_correct(r, scene) for r in results), [(r.name, r.status) for r in results]
    for q in scene.negatives:
        assert localizer.localize(q, params).status == "not_localized"
    larger = Localizer.open(scene.root, index_params=IndexParams(kcover_k=500))
    assert len(cover_of(larger.index).compressed) < localizer.model.num_points / 4
    results = [larger.localize(q, params, intrinsics[q.name]) for q in scene.queries]
    assert all(_correct(r, scene) for r in results)
    import os
    from pathlib import Path

    assert any((Path(os.environ["CWLOC_CACHE"]) / VIEWS_KIND).iterdir())


def test_compressed_model_for_p2f(scene, localizer, intrinsics):
    params = LocalizeParams(method="p2f", model_points="compressed")
    ps = point_set(localizer.index, "compressed")
    assert len(ps) == len(cover_of(localizer.index).compressed)
    results = [localizer.localize(q, params, intrinsics[q.name]) for q in scene.queries]
    assert sum(_correct(r, scene) for r in results) >= len(scene.queries) - 1
    assert all(r.counts["nn_queries"] < len(ps) for r in results)
