"""End to end on the generated street scene: real SIFT, real COLMAP model, real RANSAC."""

import json
import logging
import subprocess
import sys

import numpy as np
import pytest
from conftest import unless_localized_expect_failure

from cwloc.localizer import Localizer
from cwloc.methods import METHODS
from cwloc.model.camera import pose_errors, read_pose_file
from cwloc.model.reader import Database
from cwloc.params import LocalizeParams
from cwloc.photo.read import extract_features, read_photo

# The accuracy bounds below were measured with one SIFT pass at full resolution (COLMAP's
# extraction, as the database's); a coarse first pass trades accuracy for speed (an octave-0
# pass on these 640 px photos measured cw known focal ≤ 0.017 m, estimated ≤ 0.124 m).
FULL = {"coarse_image_size": 0}
# cw, known focal, seeds 0-2: centre error ≤ 0.0063 m, rotation ≤ 0.022° (measured)
MAX_CENTER_ERROR = 0.02  # metres (scene units)
MAX_ROTATION_ERROR = 0.1  # degrees
# Focal estimated, every method, the 6 queries (poses refined on the place check's guided
# matches): ≤ 0.018 m, focal within 0.3 % (measured)
ESTIMATED_CENTER_ERROR = 0.05
ESTIMATED_ROTATION_ERROR = 0.15


def _errors(result, scene):
    return pose_errors(result.cam_from_world, scene.gt_pose(result.name))


def test_query_descriptors_equal_database_rows(scene):
    """The query extractor reproduces COLMAP's database extraction bit for bit."""
    name = sorted(p.name for p in scene.images_dir.iterdir())[0]
    feats = extract_features(read_photo(scene.images_dir / name))
    with Database(scene.database) as db:
        image_id = next(i for i, n in db._names.items() if n == name)
        rows = db.descriptors(image_id)
    assert feats.descriptors.shape == rows.shape
    assert np.array_equal(feats.descriptors, rows)


def test_cw_localizes_every_query_with_known_focal(scene, localizer, intrinsics):
    for q in scene.queries:
        r = localizer.localize(q, LocalizeParams(focal_mode="known", **FULL), intrinsics[q.name])
        assert r.localized, r.reason
        dc, dr = _errors(r, scene)
        assert dc < MAX_CENTER_ERROR and dr < MAX_ROTATION_ERROR, (q.name, dc, dr)
        assert r.num_inliers >= 12 and r.mean_reprojection_error < 1.0
        assert r.focal_source == "given"
        assert set(r.timings) >= {"features", "forward", "ratio_test", "back_matching", "ransac"}
        assert r.counts["forward_matches"] <= 200 and r.counts["clusters_visited"] <= 20


def test_cw_estimates_the_focal_length(scene, localizer):
    for q in scene.queries:
        r = localizer.localize(q, LocalizeParams(focal_mode="estimate", **FULL))
        assert r.localized, r.reason
        assert r.focal_source == "estimated"
        assert abs(r.intrinsics.fx / scene.spec.focal - 1) < 0.01
        dc, dr = _errors(r, scene)
        assert dc < ESTIMATED_CENTER_ERROR and dr < ESTIMATED_ROTATION_ERROR, (q.name, dc, dr)


@pytest.mark.parametrize("method", ["cw", "global", "exhaustive"])
def test_negatives_are_not_localized(scene, localizer, method):
    for q in scene.negatives:
        r = localizer.localize(q, LocalizeParams(method=method))
        assert r.status == "not_localized", (q.name, r.num_inliers)
        assert r.reason


# Every method, every query, known focal. Measured (seeds 0-2, each method, all 6 queries):
# centre error ≤ 0.0068 m, rotation ≤ 0.023° (the benchmark's scene M: q3 ≤ 0.006 m).
# Since the poses are refined on the place check's guided matches (03f5c49), the former
# misses pass on three builds of the test scene (its seed 0; 2026-12-16): p2f-seedless q4
# localized, no longer ambiguous; p2f-seedless q1/q5 and exhaustive q1 ≤ 0.0044 m (were
# 0.023-0.030 m).
METHOD_CENTER_ERROR = 0.02  # m
METHOD_ROTATION_ERROR = 0.1  # degrees
QUERY_NAMES = [f"q{i}.png" for i in range(6)]  # the test scene's queries (asserted below)
# Build-dependent (a fresh clone's scene, 2026-12-16, after the flags of 8f8e41b): VF+GF's
# match sets make ~2,700 inliers, 700 of them on unique structure, and the place check
# counts only the predicted points left over, so its unique support can fall short of the
# level: q1 came back ambiguous for vf and gf on one build (unique log10 p -3.3 / -3.9,
# level -4.6; gf listed only the twin), localized on another (-8.4 / -7.5; vfgf -5.0 / -10.4).
# Reported on issue 11: the inliers' own support should count (e.g. fitted on a held-out half).
# A localized result is checked on every build (never a wrong camera); an ambiguous one is
# an expected failure (``unless_localized_expect_failure``).
VFGF_Q1 = "VFGF_Q1: place check power, build-dependent"


@pytest.mark.parametrize("query", QUERY_NAMES)
@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_localizes_every_query(scene, localizer, intrinsics, memo_features, method,
                                           query):  # fmt: skip
    assert [q.name for q in scene.queries] == QUERY_NAMES
    q = scene.queries[QUERY_NAMES.index(query)]
    r = localizer.localize(q, LocalizeParams(method=method, **FULL), intrinsics[q.name])
    if method in ("vf", "gf", "vfgf") and query == "q1.png":
        unless_localized_expect_failure(r, scene.gt_pose(q.name), VFGF_Q1)
    assert r.status == "localized", (r.status, r.reason)
    dc, dr = _errors(r, scene)
    assert dc < METHOD_CENTER_ERROR and dr < METHOD_ROTATION_ERROR, (dc, dr)


def test_index_cache_reload_is_identical(scene, localizer, caplog):
    with caplog.at_level(logging.INFO, logger="cwloc"):
        again = Localizer.open(scene.root)  # its speed is the benchmark's business
    assert any("index loaded from cache" in r.getMessage() for r in caplog.records)
    assert not any("index built" in r.getMessage() for r in caplog.records)
    assert again.key == localizer.key and again.index is not localizer.index
    for name in ("view_cluster", "view_nn_dist", "cluster_views", "point_clusters"):
        assert np.array_equal(getattr(again.index, name), getattr(localizer.index, name))
    assert np.array_equal(again.model.descriptors, localizer.model.descriptors)


def test_cli_localize_writes_json_and_pose_file(scene, tmp_path):
    out, poses = tmp_path / "r.json", tmp_path / "poses.txt"
    photos = [str(scene.queries[0]), str(scene.negatives[0])]
    cmd = [sys.executable, "-m", "cwloc.cli", "-q", "localize", str(scene.root), *photos,
           "--intrinsics", str(scene.intrinsics_file),
           "--out", str(out), "--poses", str(poses)]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    doc = json.loads(out.read_text())
    assert [r["status"] for r in doc["results"]] == ["localized", "not_localized"]
    est = read_pose_file(poses)
    assert list(est) == [scene.queries[0].name]
    r, t = scene.gt_poses[scene.queries[0].name]
    assert pose_errors(est[scene.queries[0].name], np.hstack([r, t[:, None]]))[0] < MAX_CENTER_ERROR
    # an unusable photo in the batch: the rest still localizes, exit code 1
    cmd[cmd.index(photos[1])] = str(tmp_path / "missing.jpg")
    run = subprocess.run(cmd, capture_output=True, text=True)
    assert run.returncode == 1
    statuses = [r["status"] for r in json.loads(out.read_text())["results"]]
    assert statuses == ["localized", "error"]
    assert "missing.jpg: photo not found" in run.stdout
