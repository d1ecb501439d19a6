"""Issue 16, the smoother's confidence regions (``cwloc.clip.run``): a frame's centre
information from its inliers' reprojection errors is the inverse of the centre's actual
scatter under pixel noise (Monte Carlo on a view down a street: its weak direction is
found), and the region's point nearest a target moves along the weak direction only."""

import numpy as np

from cwloc.clip.run import CHI2_3_99, centre_estimate, nearest_in_region
from cwloc.model.camera import Intrinsics, projection_center

SIGMA = 1.0  # px of pixel noise


def _street_view(rng):
    """A camera at the origin looking down +z at points 8–60 m ahead in a 10 m × 6 m
    corridor (a view down a street), and the noiseless projections."""
    camera = Intrinsics("PINHOLE", 640, 480, (560.0, 560.0, 320.0, 240.0))
    xyz = np.c_[rng.uniform(-5, 5, 80), rng.uniform(-3, 3, 80), rng.uniform(8, 60, 80)]
    cfw = np.eye(3, 4)
    xy = np.asarray(camera.to_pycolmap().img_from_cam(xyz), np.float64)
    return camera, cfw, xyz, xy


def test_centre_information_matches_the_scatter_under_pixel_noise():
    rng = np.random.default_rng(0)
    camera, cfw, xyz, xy = _street_view(rng)
    centres, infos = [], []
    for _ in range(150):
        noisy = xy + rng.normal(0, SIGMA, xy.shape)
        centre, info = centre_estimate(cfw, camera, noisy, xyz)
        centres.append(centre)
        infos.append(info)
    centres = np.array(centres)
    scatter = np.cov(centres.T)
    predicted = np.linalg.inv(np.median(infos, axis=0))
    # the estimate is unbiased and its predicted covariance is the scatter's (per direction:
    # the variances along the predicted principal axes within 35 %, 150 draws)
    assert np.linalg.norm(centres.mean(0) - projection_center(cfw)) < 3 * np.sqrt(
        np.trace(scatter) / len(centres)
    )
    lam, vec = np.linalg.eigh(predicted)
    observed = np.einsum("ij,jk,ki->i", vec.T, scatter, vec)
    assert np.all(np.abs(observed / lam - 1) < 0.35), (observed, lam)
    # the weakest direction of this view down a street is its depth (its variance 5.9× the
    # strongest direction's here)
    assert abs(vec[2, -1]) > 0.9 and lam[-1] > 4 * lam[0]


def test_nearest_in_region_moves_along_the_weak_direction_only():
    info = np.diag([100.0, 100.0, 1.0])  # well fixed across, weakly along z
    centre = np.zeros(3)
    inside = np.array([0.1, 0.1, 2.0])
    assert nearest_in_region(inside, centre, info) is inside
    target = np.array([1.0, 0.0, 2.0])
    got = nearest_in_region(target, centre, info)
    assert np.isclose(got @ info @ got, CHI2_3_99, rtol=1e-6)  # on the boundary
    assert got[0] < 0.3 and got[2] > 1.9  # z followed (almost all the way), x not
