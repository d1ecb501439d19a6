"""Verification by guided matching (``verify/guided.py``, ``verify/places.py``): the binomial
bound, a weak pose at a place the photo does not show refused, a weak true pose kept, a weak
RANSAC pose (fewer than min_inliers) checked as a hypothesis, the three-places case, and the
evidence in the CLI's JSON."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from cwloc.localizer import WEAK_MIN_DISTINCT
from cwloc.matches import Matches
from cwloc.methods import METHODS
from cwloc.model.camera import pose_errors, projection_center
from cwloc.params import LocalizeParams
from cwloc.photo.read import extract_gray, read_photo
from cwloc.verify.guided import log10_binom_cdf, log10_binom_sf, predict
from cwloc.verify.places import verify_place
from cwloc.verify.pose import estimate_pose, reprojection_errors

WEAK = 14  # inliers of the weak poses (vfgf wrote a wrong pose with 14 on a real castle photo)


def test_binomial_tails_are_exact():
    for n, p in ((10, 0.3), (40, 0.01), (200, 0.5)):
        pmf = [math.comb(n, j) * p**j * (1 - p) ** (n - j) for j in range(n + 1)]
        for k in (0, 1, n // 3, n):
            assert math.isclose(10 ** log10_binom_sf(k, n, p), sum(pmf[k:]), rel_tol=1e-9)
            assert math.isclose(10 ** log10_binom_cdf(k, n, p), sum(pmf[: k + 1]), rel_tol=1e-9)
    assert log10_binom_sf(300, 1000, 1e-3) < -300  # no underflow to 0: a finite margin


def test_points_sharing_a_photo_cell_are_one_trial():
    """``guided._support`` over cells: 100 predicted points, chance 0.02 each, four to a
    cell. Twelve found in three cells (a look-alike sign matched point after point) are
    strong evidence as points and chance as cells; twelve found in twelve cells stay strong;
    a cell per point is the points' own test."""
    from cwloc.verify.guided import _support

    def tail(k, n, p):
        return math.log10(sum(math.comb(n, j) * p**j * (1 - p) ** (n - j) for j in range(k, n + 1)))

    n, q = 100, 0.02
    p_i, cells = np.full(n, q), np.arange(n) // 4
    p_cell = 1 - (1 - q) ** 4
    clumped, spread = np.zeros(n, bool), np.zeros(n, bool)
    clumped[:12] = True  # cells 0, 1, 2 whole
    spread[::4][:12] = True  # one point in each of cells 0..11
    as_points = _support(clumped, clumped, p_i, np.arange(n))
    assert math.isclose(as_points.log10_p, tail(12, n, q), rel_tol=1e-9)
    assert as_points.log10_p < -6
    for found, hit in ((clumped, 3), (spread, 12)):
        s = _support(found, found, p_i, cells)
        assert (s.predicted, s.support, s.cells, s.cell_support) == (n, 12, 25, hit)
        assert math.isclose(s.log10_p, tail(hit, 25, p_cell), rel_tol=1e-9)
    assert _support(clumped, clumped, p_i, cells).log10_p > -1
    assert _support(spread, spread, p_i, cells).log10_p < -6


@pytest.fixture(scope="module")
def photo(scene, localizer, intrinsics):
    """A query with unique context: its features, camera and the cw matches."""
    q = scene.queries[1]
    p = LocalizeParams()
    feats = extract_gray(read_photo(q).gray, p.max_features, p.first_octave, p.max_image_size)
    desc = feats.descriptors.astype(np.float32)
    matches = METHODS["cw"](localizer.index, desc, p)
    return q, feats, desc, intrinsics[q.name], matches


def _weak_pose(index, feats, camera, cam_from_world, seed=0):
    """A pose fitted to WEAK correspondences that agree with ``cam_from_world``: points it
    predicts visible, each paired with the photo feature nearest its projection."""
    pred = predict(index, cam_from_world, camera, LocalizeParams())
    gap = np.linalg.norm(feats.xy[None] - pred.uv[:, None], axis=2)
    nearest, dist = gap.argmin(1), gap.min(1)
    order = np.random.default_rng(seed).permutation(np.flatnonzero(dist < 3.0))[:WEAK]
    feature, point = nearest[order], pred.points[order]
    pose = estimate_pose(feats.xy[feature], index.model.xyz[point], camera, False, LocalizeParams())
    assert pose is not None and pose.num_inliers >= 12
    return feature, point, pose


def test_weak_pose_at_a_place_the_photo_does_not_show_is_refused(scene, localizer, photo):
    q, feats, desc, camera, _ = photo
    here = projection_center(scene.gt_pose(q.name))
    others = [o for o in scene.queries if o != q]
    far = max(others, key=lambda o: np.linalg.norm(projection_center(scene.gt_pose(o.name)) - here))
    wrong = scene.gt_pose(far.name)
    assert np.linalg.norm(projection_center(wrong) - here) > 10
    feature, point, pose = _weak_pose(localizer.index, feats, camera, wrong)
    verdict = verify_place(localizer.index, feats.xy, desc, feature, point, pose, camera, False,
                           LocalizeParams())  # fmt: skip
    assert verdict.status == "not_localized", verdict
    assert "not beyond chance" in verdict.reason


def test_weak_true_pose_is_kept(scene, localizer, photo):
    """The same test keeps a pose as weakly supported at the true place: its predicted
    points are found far beyond chance."""
    q, feats, desc, camera, _ = photo
    truth = scene.gt_pose(q.name)
    feature, point, pose = _weak_pose(localizer.index, feats, camera, truth)
    verdict = verify_place(localizer.index, feats.xy, desc, feature, point, pose, camera, False,
                           LocalizeParams())  # fmt: skip
    assert verdict.status == "localized", verdict
    assert pose_errors(verdict.candidates[0].pose.cam_from_world, truth)[0] < 0.5
    ev = verdict.candidates[0].evidence.unique
    # beyond chance as the decision defines it: the binomial bound past the level α / 2H (a
    # ratio of 5 × the chance count, asserted here before, is no such test: a fresh build of
    # this street gave 536 against 111.3, 4.8 ×, at log10 p −245 against a level of −4.6)
    assert ev.log10_p <= verdict.level and verdict.margin > 0


FEW = 8  # RANSAC inliers of a weak pose: fewer than min_inliers (12), 6 distinct at least


def _cw_keeping(monkeypatch, choose):
    """cw whose matches are replaced by ``choose(matches, photo_xy)``'s (features, points):
    a method that lost most of a photo's matches (as the ratio test loses a reused facade's
    to their look-alikes), RANSAC then finding a weak pose."""
    cw = METHODS["cw"]

    def cut(index, desc, p, query=None):
        m = cw(index, desc, p, query)
        feature, point = choose(m, query.xy)
        return Matches(feature, point, m.counts, m.timings, m.cluster_votes)

    monkeypatch.setitem(METHODS, "cw", cut)


def _spread(features: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """FEW positions into ``features``, at distinct pixels, evenly over their order."""
    pixel = np.round(xy[features]).astype(np.int64)
    distinct = np.sort(np.unique(pixel, axis=0, return_index=True)[1])
    return distinct[np.linspace(0, len(distinct) - 1, FEW).astype(int)]


def test_weak_ransac_pose_at_the_true_place_becomes_a_checked_hypothesis(
    scene, localizer, intrinsics, monkeypatch
):
    """RANSAC finds FEW inliers (the matches that agree with the true pose cut to FEW):
    the pose goes to the place check, whose guided matching finds what it predicts beyond
    chance, and the pose reported is re-solved on those matches (min_inliers at least)."""
    q = scene.queries[1]
    truth = scene.gt_pose(q.name)
    camera = intrinsics[q.name]

    def choose(m, xy):
        err = reprojection_errors(truth, camera, xy[m.feature], localizer.model.xyz[m.point])
        agree = np.flatnonzero(err < 2.0)
        pick = agree[_spread(m.feature[agree], xy)]
        return m.feature[pick], m.point[pick]

    _cw_keeping(monkeypatch, choose)
    p = LocalizeParams()
    r = localizer.localize(q, p, camera)
    assert WEAK_MIN_DISTINCT <= r.counts["ransac_inliers"] < p.min_inliers  # a weak pose
    assert r.status == "localized", r.reason
    assert r.num_inliers >= p.min_inliers  # re-solved on the guided matches
    assert pose_errors(r.cam_from_world, truth)[0] < 0.5
    assert r.margin > 0  # its support passed the decision's level α / 2H
    off = localizer.localize(q, LocalizeParams(place_check="off"), camera)
    assert off.status == "not_localized"  # without the check, a weak pose is no pose


def test_weak_ransac_pose_on_a_negative_photo_is_not_localized(
    scene, localizer, intrinsics, monkeypatch
):
    """A photo of another street, FEW of its features matched to the points a query's true
    pose projects nearest them: RANSAC finds that weak pose, and the place check refuses
    it, its support not beyond chance."""
    q = scene.queries[0]
    truth, camera = scene.gt_pose(q.name), intrinsics[q.name]
    pred = predict(localizer.index, truth, camera, LocalizeParams())

    def choose(m, xy):
        gap = np.linalg.norm(xy[None] - pred.uv[:, None], axis=2)
        nearest, close = gap.argmin(1), np.flatnonzero(gap.min(1) < 2.0)
        pick = close[_spread(nearest[close], xy)]
        return nearest[pick], pred.points[pick]

    _cw_keeping(monkeypatch, choose)
    p = LocalizeParams()
    for negative in scene.negatives:
        r = localizer.localize(negative, p, camera)
        assert WEAK_MIN_DISTINCT <= r.counts["ransac_inliers"] < p.min_inliers  # a weak pose
        assert r.status == "not_localized", (negative.name, r.status, r.num_inliers)
        assert "weak pose" in r.reason and "not beyond chance" in r.reason, r.reason


def test_place_check_off_reports_the_best_pose(localizer, photo):
    _, feats, desc, camera, m = photo
    pose = estimate_pose(
        feats.xy[m.feature], localizer.model.xyz[m.point], camera, False, LocalizeParams()
    )
    off = LocalizeParams(place_check="off")
    verdict = verify_place(localizer.index, feats.xy, desc, m.feature, m.point, pose, camera,
                           False, off)  # fmt: skip
    assert verdict.status == "localized" and verdict.candidates[0].pose is pose


def test_cli_json_lists_each_candidates_support_expected_and_p_value(scene, tmp_path):
    from cwloc_scenes.synth import facade_only_views

    views = facade_only_views(scene.spec, tmp_path, per_facade=1)
    photo = tmp_path / sorted(views)[0]
    out, table = tmp_path / "r.json", tmp_path / "intrinsics.txt"
    queries = scene.intrinsics_file.read_text()
    camera = queries.splitlines()[0].split(" ", 1)[1]  # the facade photos have the queries' camera
    table.write_text(f"{photo.name} {camera}\n{queries}")
    cmd = [sys.executable, "-m", "cwloc.cli", "-q", "localize", str(scene.root), str(photo),
           str(scene.queries[0]), "--intrinsics", str(table), "--out", str(out)]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    facade, query = json.loads(out.read_text())["results"]
    assert facade["status"] == "ambiguous" and len(facade["candidates"]) >= 2
    assert query["status"] == "localized"
    for c in facade["candidates"] + query["candidates"] + query["rejected"]:
        for kind in ("unique", "repeated"):
            assert {"predicted", "support", "expected", "p_value", "log10_p"} <= set(c[kind])
            assert c[kind]["support"] <= c[kind]["predicted"]
        assert c["verdict"] in ("reported", "candidate", "ruled out", "not beyond chance")
    assert query["candidates"][0]["verdict"] == "reported" and query["margin"] > 0
    assert "verification" in query["timings"] and "verification_cpu" in query["timings"]
