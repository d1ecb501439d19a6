"""RANSAC's pose when its most-supported model is degenerate (``localizer._fit_pose``): the
copies of one point standing in line with a camera, matched at one photo feature, count as
15 inliers of 2 distinct; RANSAC runs again without them and finds the photo's pose."""

import numpy as np

from cwloc.localizer import WEAK_MIN_DISTINCT, _fit_pose
from cwloc.model.camera import Intrinsics
from cwloc.params import LocalizeParams
from cwloc.verify.pose import estimate_pose
from cwloc.verify.sanity import distinct_inliers

FOCAL, CX, CY = 700.0, 400.0, 300.0


def test_a_degenerate_pose_is_fitted_again_without_its_inliers():
    rng = np.random.default_rng(1)
    camera = Intrinsics("SIMPLE_PINHOLE", 800, 600, (FOCAL, CX, CY))
    truth = np.hstack([np.eye(3), [[0.0], [0.0], [10.0]]])
    real = np.c_[rng.uniform(-4, 4, (10, 2)), rng.uniform(-1, 1, 10)]
    cam = real @ truth[:, :3].T + truth[:, 3]
    xy_real = cam[:, :2] / cam[:, 2:] * FOCAL + [CX, CY]
    # 15 points on the ray of pixel (100, 100) of a camera at (30, 0, 0), all matched there
    ray = np.array([(100 - CX) / FOCAL, (100 - CY) / FOCAL, 1.0])
    line = np.array([30.0, 0, 0]) + np.outer(np.linspace(5, 20, 15), ray)
    xy = np.r_[xy_real, np.full((15, 2), 100.0)]
    xyz, points = np.r_[real, line], np.arange(25)
    p = LocalizeParams()
    plain = estimate_pose(xy, xyz, camera, False, p)
    inl = plain.inlier_mask
    assert plain.num_inliers >= 12  # RANSAC's best model: the line's copies and two more
    assert distinct_inliers(points[inl], xy[inl]) < WEAK_MIN_DISTINCT
    pose = _fit_pose(xy, xyz, points, camera, False, p)
    assert not pose.inlier_mask[10:].any()
    assert pose.num_inliers >= WEAK_MIN_DISTINCT
    assert np.abs(pose.cam_from_world - truth).max() < 1e-6
