"""Cheng et al.'s two-stage outlier filter (lib/cwloc/vfgf/): image voting and re-ranking on
a hand-made visibility graph, locally visible points and Eq. 7 on constructed geometry, the GF
RANSAC on synthetic correspondences, and vf / gf / vfgf end to end on the generated scene."""

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from conftest import unless_localized_expect_failure

from cwloc import argparams, matches
from cwloc.cw.index import csr
from cwloc.errors import CwlocError
from cwloc.methods import METHODS
from cwloc.model.camera import pose_errors
from cwloc.params import METHODS as METHOD_NAMES
from cwloc.params import LocalizeParams
from cwloc.photo.read import extract_features, read_photo
from cwloc.verify.pose import reprojection_errors
from cwloc.vfgf import cones, geometry, match_sets, pipeline, visibility

MAX_CENTER_ERROR = 0.05  # the bounds of test_localize_e2e.py
MAX_ROTATION_ERROR = 0.2

# --- a hand-made visibility graph: 4 images, 6 points -------------------------------------
#   p0: I0 I1   p1: I0   p2: I1 I2   p3: I3   p4: I0 I3   p5: I2
#   |P(I)| = 3, 2, 2, 2
PAIRS = np.array([(0, 0), (0, 1), (1, 0), (2, 1), (2, 2), (3, 3), (4, 0), (4, 3), (5, 2)])


def _graph():
    point_images, starts = csr(PAIRS[:, 0], PAIRS[:, 1].astype(np.int32), 6)
    seen = visibility.image_point_counts(point_images, 4)
    return point_images, starts, seen


def test_image_point_counts():
    assert _graph()[2].tolist() == [3, 2, 2, 2]


def test_one_vote_per_feature_per_image_weighted_by_points_seen():
    point_images, starts, seen = _graph()
    # f0 matches p1 and p4 (both seen by I0: one vote for I0; p4 also gives I3 a vote),
    # f1 → p0, f2 → p2, f3 → p3
    feature, point = np.array([0, 0, 1, 2, 3]), np.array([1, 4, 0, 2, 3])
    v = visibility.vote_images(feature, point, point_images, starts, seen, seed=0)
    assert v.votes.tolist() == [2, 2, 1, 2]  # Eq. 1
    np.testing.assert_allclose(v.scores, v.votes / np.sqrt([3, 2, 2, 2]))  # Eq. 2
    # re-ranking: I0 comes last at equal votes (it sees more points); ≤ 1 vote is dropped
    assert visibility.rerank(v.votes, v.scores, top_k=20).tolist() == [1, 3, 0]
    assert visibility.rerank(v.votes, v.scores, top_k=1).tolist() == [1]
    # f0's vote for I0 is carried by one of its two matches, drawn at random (seeded)
    picks = set()
    for seed in range(20):
        v = visibility.vote_images(feature, point, point_images, starts, seen, seed=seed)
        pairs = set(zip(v.rep_match.tolist(), v.rep_image.tolist(), strict=True))
        assert len(pairs) == 7 and {(1, 3), (2, 0), (2, 1), (3, 1), (3, 2), (4, 3)} <= pairs
        f0 = {m for m, i in pairs if i == 0 and m in (0, 1)}
        assert len(f0) == 1
        picks |= f0
    assert picks == {0, 1}
    a = visibility.vote_images(feature, point, point_images, starts, seen, seed=3)
    b = visibility.vote_images(feature, point, point_images, starts, seen, seed=3)
    assert np.array_equal(a.rep_match, b.rep_match)


def test_visibility_filter_keeps_top_image_votes_and_recovers_unmatched_features():
    point_images, starts, _ = _graph()
    index = SimpleNamespace(point_images=point_images, point_image_start=starts,
                            model=SimpleNamespace(num_images=4))  # fmt: skip
    feature = np.array([0, 0, 1, 2, 3, 4, 1, 5])
    point = np.array([0, 1, 0, 2, 3, 4, 5, 5])
    relaxed = np.array([1, 1, 1, 1, 1, 0, 0, 0], bool)  # the last three fail the relaxed test
    m = match_sets.Candidates(feature, point, dist2=np.where(relaxed, 0.1, 0.9),
                        next_dist2=np.ones(8), rank=np.zeros(8, np.int64))  # fmt: skip
    m_f, m_v, _, top, recovered = visibility.visibility_filter(index, m, LocalizeParams())
    assert len(m_f) == 5 and top.tolist() == [1, 0]
    got = set(zip(m_v.feature.tolist(), m_v.point.tolist(), strict=True))
    # Eq. 3: f3 → p3 only votes for I3 (1 vote: dropped); the matches voting for I1, I0 stay
    assert {(0, 0), (1, 0), (2, 2)} <= got and (3, 3) not in got
    # augmentation: f4 → p4 (seen by the top image I0) recovered; f1 → p5 not (f1 is
    # matched); f5 → p5 not (p5 is only seen by I2, outside the top K)
    assert (4, 4) in got and (1, 5) not in got and (5, 5) not in got
    assert recovered == 1 and len(m_v) in (4, 5)  # + f0 → p1 when it carried I0's vote


# --- locally visible points and Eq. 7 -------------------------------------------------------


def _visibility():
    xyz = np.zeros((2, 3))
    centers = np.array([[0.0, -10, 0], [5, -10, 0], [0, -80, 0]])
    # point 0 seen from cameras 0, 1 (within T_local); point 1 also from camera 2 (80 m away)
    point_images, starts = csr(np.array([0, 0, 1, 1]), np.array([0, 1, 0, 2]), 2)
    return xyz, cones.local_visibility(xyz, centers, point_images, starts, 50.0, 4.0)


def test_locally_visible_points():
    xyz, vis = _visibility()
    assert vis.local.tolist() == [True, False]  # Eq. 4
    mean_dir = np.array([0, -1, 0]) + np.array([5, -10, 0]) / np.hypot(5, 10)
    np.testing.assert_allclose(vis.axis[0], mean_dir / np.linalg.norm(mean_dir), atol=1e-6)
    assert vis.radius[0] == pytest.approx(min(4 * (10 + np.hypot(5, 10)) / 2, 50), rel=1e-6)
    assert vis.radius[1] == pytest.approx(50)  # r = min(α · dist(p), T_local)


def test_camera_inside_the_cone_passes_eq7_and_outside_fails():
    xyz, vis = _visibility()
    r = float(vis.radius[0])  # ≈ 42.4
    cams = np.array([
        [3.0, -20, 0],  # inside: 20 m, 5° off the axis (13° from −y towards +x)
        [0, 10, 0],  # behind the point
        [0, -(r + 2), 0],  # 13° off the axis but beyond the radius
        [-30, -10, 0],  # within the radius but 85° off the axis
        [-5, -r + 3, 4],  # inside, near the radius
    ])  # fmt: skip
    ok = cones.in_visibility_cone(cams, xyz[:1], vis.axis[:1], vis.radius[:1], 60.0)[:, 0]
    assert ok.tolist() == [True, False, False, False, True]
    wide = cones.in_visibility_cone(cams, xyz[:1], vis.axis[:1], vis.radius[:1], 90.0)[:, 0]
    assert wide[3] and not wide[1]  # λ is the cone half-angle


def test_inlier_test_combines_eq7_and_eq8():
    """A match of a locally visible point that reprojects well is an inlier only when the
    centre lies in its cone; with cone_only (the literal reading) the cone alone decides."""
    xyz = np.array([[0.0, 0, 10], [1, 0, 10], [0, 1, 10]])
    xn = xyz[:, :2] / xyz[:, 2:]
    xn[2] += 0.5  # match 2 reprojects badly
    vis = cones.LocalVisibility(np.array([True, True, False]),
                               np.array([[0, 0, -1.0], [0, 0, 1.0], [0, 0, -1]], np.float32),
                               np.full(3, 50.0, np.float32))  # fmt: skip
    hyp = geometry.Hypotheses(np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 3), np.int64))
    test = geometry.InlierTest.build(xn, xyz, vis, np.arange(3), 60.0, 0.01)
    # centre (0, 0, 0): in point 0's cone (axis −z), not in point 1's (axis +z)
    assert test(hyp)[0].tolist() == [True, False, False]
    literal = geometry.InlierTest.build(xn, xyz, vis, np.arange(3), 60.0, 0.01, cone_only=True)
    assert literal(hyp)[0].tolist() == [True, False, False]
    xn_bad = xn.copy()
    xn_bad[0] += 0.5
    assert geometry.InlierTest.build(xn_bad, xyz, vis, np.arange(3), 60.0, 0.01)(hyp)[0, 0] == 0
    assert geometry.InlierTest.build(xn_bad, xyz, vis, np.arange(3), 60.0, 0.01, True)(hyp)[0, 0]
    hyp.sample[0] = [0, 1, 2]
    assert test.plausible(hyp).tolist() == [False]  # point 1's cone rejects the hypothesis
    hyp.sample[0] = [0, 2, 2]
    assert test.plausible(hyp).tolist() == [True]


def test_gf_ransac_finds_the_pose_among_70_percent_outliers():
    rng = np.random.default_rng(0)
    n, inl = 400, 120
    xyz = rng.uniform([-10, -5, 8], [10, 5, 30], (n, 3))
    rvec, t = np.array([0.05, -0.2, 0.1]), np.array([0.3, -0.2, 1.0])
    rot = cv2.Rodrigues(rvec)[0]
    cam = xyz @ rot.T + t
    xn = cam[:, :2] / cam[:, 2:]
    xn[inl:] = rng.uniform(-0.6, 0.6, (n - inl, 2))  # outliers
    feature = rng.permutation(n)
    samples = geometry.minimal_samples(feature, 1000, seed=0)
    assert len(samples) == 1000
    assert (np.diff(np.sort(feature[samples], 1), axis=1) > 0).all()
    hyp = geometry.p3p_hypotheses(xn, xyz, samples)
    vis = cones.LocalVisibility(np.zeros(n, bool), np.zeros((n, 3), np.float32),
                               np.zeros(n, np.float32))  # fmt: skip
    test = geometry.InlierTest.build(xn, xyz, vis, np.arange(n), 60.0, 2 / 500)
    best, mask = geometry.best_hypothesis(hyp, test)
    assert np.flatnonzero(mask).tolist() == list(range(inl))
    np.testing.assert_allclose(hyp.rotation[best], rot, atol=1e-6)
    np.testing.assert_allclose(hyp.translation[best], t, atol=1e-6)


# --- registry and parameters --------------------------------------------------------------


def test_methods_selectable_everywhere():
    for name in ("vfgf", "vf", "gf"):
        assert name in METHOD_NAMES and name in METHODS
        assert LocalizeParams(method=name).method == name
    import argparse

    parser = argparse.ArgumentParser()
    argparams.add_all_params(parser)
    args = parser.parse_args(["--method", "vfgf", "--vf-top-images", "200", "--gf-lambda", "45"])
    _, p = argparams.params_from_args(args)
    assert (p.method, p.vf_top_images, p.gf_lambda) == ("vfgf", 200, 45.0)
    d = LocalizeParams()
    assert (d.vf_num_nn, d.vf_adaptive, d.vf_top_images, d.gf_t_local, d.gf_alpha) == (
        3, 0.7, 20, 50.0, 4.0,
    )  # fmt: skip
    assert (d.gf_lambda, d.gf_iterations) == (60.0, 1000)
    for bad in ({"vf_num_nn": 0}, {"vf_adaptive": 1.5}, {"gf_lambda": 0}, {"gf_scale": 0}):
        with pytest.raises(CwlocError):
            LocalizeParams(**bad)


# --- end to end on the generated street scene ---------------------------------------------


def test_local_visibility_is_its_own_cache_entry(localizer):
    kind = localizer.index.cache_root / "vfgf"  # earlier tests may have made entries too

    def entries():
        return set(kind.iterdir()) if kind.is_dir() else set()

    cones._MEMO.clear()
    p = LocalizeParams(method="vfgf")
    vis = cones.open_local_visibility(localizer.index, p)
    for folder in entries():
        assert (folder / "local.npz").is_file() and (folder / "meta.json").is_file()
    cones._MEMO.clear()
    before = entries()
    again = cones.open_local_visibility(localizer.index, p)
    assert entries() == before  # read back, not built again
    assert np.array_equal(again.local, vis.local) and np.array_equal(again.axis, vis.axis)
    other = cones.open_local_visibility(localizer.index, LocalizeParams(gf_t_local=15.0))
    assert other.local.sum() < vis.local.sum()
    assert len(entries() - before) == 1  # T_local keys an entry of its own


@pytest.mark.parametrize("i", range(6))
def test_vfgf_localizes_every_query_with_known_focal(scene, localizer, intrinsics, i):
    assert len(scene.queries) == 6
    for q in scene.queries[i : i + 1]:
        r = localizer.localize(q, LocalizeParams(method="vfgf"), intrinsics[q.name])
        if i == 1:  # see VFGF_Q1 in test_localize_e2e.py: place check power, build-dependent
            unless_localized_expect_failure(r, scene.gt_pose(q.name), "VFGF_Q1")
        assert r.localized, r.reason
        dc, dr = pose_errors(r.cam_from_world, scene.gt_pose(q.name))
        assert dc < MAX_CENTER_ERROR and dr < MAX_ROTATION_ERROR, (q.name, dc, dr)
        c = r.counts
        assert c["matches_M"] >= c["matches_M_f"] >= 1 and c["matches_M_v"] >= c["matches_M_g"]
        assert 12 <= c["ransac_inliers"] <= c["matches_M_g"]  # RANSAC ran on M_g
        assert r.num_inliers >= c["ransac_inliers"]  # refined on the guided matches too
        assert {"matching", "visibility_filter", "geometry_filter", "ransac"} <= set(r.timings)


@pytest.mark.parametrize("query", [0, 1])
@pytest.mark.parametrize("method", ["vf", "gf"])
def test_vf_and_gf_alone_localize(scene, localizer, intrinsics, method, query):
    for q in scene.queries[query : query + 1]:
        r = localizer.localize(q, LocalizeParams(method=method), intrinsics[q.name])
        if query == 1:  # see VFGF_Q1 in test_localize_e2e.py: place check power, build-dependent
            unless_localized_expect_failure(r, scene.gt_pose(q.name), "VFGF_Q1")
        assert r.localized, r.reason
        dc, dr = pose_errors(r.cam_from_world, scene.gt_pose(q.name))
        assert dc < MAX_CENTER_ERROR and dr < MAX_ROTATION_ERROR, (q.name, dc, dr)
        assert ("matches_M_g" in r.counts) == (method == "gf")
        assert ("matches_M_v" in r.counts) == (method == "vf")


def test_vfgf_with_unknown_focal(scene, localizer):
    q = scene.queries[0]
    r = localizer.localize(q, LocalizeParams(method="vfgf", focal_mode="estimate"))
    assert r.localized and r.focal_source == "estimated", r.reason
    assert abs(r.intrinsics.fx / scene.spec.focal - 1) < 0.01
    dc, dr = pose_errors(r.cam_from_world, scene.gt_pose(q.name))
    assert dc < 2 * MAX_CENTER_ERROR and dr < 2 * MAX_ROTATION_ERROR


@pytest.mark.parametrize("method", ["vfgf", "vf", "gf"])
def test_negatives_are_not_localized(scene, localizer, method):
    for q in scene.negatives:
        r = localizer.localize(q, LocalizeParams(method=method))
        assert r.status == "not_localized", (q.name, r.num_inliers)


def inlier_ratios(stages, xy, xyz, cam_from_world, intrinsics, max_error=6.0):
    """Share of each stage's matches within ``max_error`` px under the ground-truth pose."""
    out = {}
    for name, s in (("M", stages.m), ("M_f", stages.m_f), ("M_v", stages.m_v),
                    ("M_g", stages.m_g)):  # fmt: skip
        if s is not None:
            err = reprojection_errors(cam_from_world, intrinsics, xy[s.feature], xyz[s.point])
            out[name] = float((err <= max_error).mean()) if len(err) else float("nan")
    return out


def test_geometry_filter_raises_the_inlier_ratio(scene, localizer, intrinsics):
    """The stage arrays a benchmark reads: M_g is (nearly) all correct under the ground truth,
    and the literal reading of Eq. 7 (cone replaces reprojection) is not."""
    q = scene.queries[0]
    feats = extract_features(read_photo(q))
    query = matches.QueryGeometry(feats.xy, intrinsics[q.name], False)
    desc = feats.descriptors.astype(np.float32)
    p = LocalizeParams(method="vfgf")
    st = pipeline.run(localizer.index, desc, p, query)
    ratios = inlier_ratios(st, feats.xy, localizer.model.xyz, scene.gt_pose(q.name),
                                intrinsics[q.name])  # fmt: skip
    assert set(ratios) == {"M", "M_f", "M_v", "M_g"}
    assert ratios["M_g"] > 0.98 and ratios["M_g"] > ratios["M_v"] >= ratios["M"] - 0.02
    assert len(st.m_g) >= 100
    literal = pipeline.run(localizer.index, desc, p, query, cone_only=True)
    lit = inlier_ratios(literal, feats.xy, localizer.model.xyz, scene.gt_pose(q.name),
                             intrinsics[q.name])  # fmt: skip
    assert lit["M_g"] < 0.9
