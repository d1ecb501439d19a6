"""The faster index build (v_NN by a FLANN k-means tree, once per point; the look-alike search
skipped where implied) on the generated street: place-check flags bit for bit as kd-trees for
v_NN (64 checks) and as the flags' definition, v_NN never below the exact distance, and the
build's stages reported as one progress bar."""

import cv2
import numpy as np
import pytest

from cwloc.cw import repetition
from cwloc.cw.index import build_index, csr, exact_nearest
from cwloc.model.reader import load_model, resolve_paths
from cwloc.params import IndexParams

CLUSTERS = 3  # ~30k views per cluster: v_NN by FLANN, as in the 1M-view scene's clusters


@pytest.fixture(scope="module")
def builds(scene):
    model = load_model(resolve_paths(scene.root))
    seen = []
    fast = build_index(model, IndexParams(clusters=CLUSTERS),
                       progress=lambda stage, f: seen.append((stage, f)))  # fmt: skip
    former = build_index(model, IndexParams(clusters=CLUSTERS, vnn_branching=0, vnn_checks=64))
    return model, fast, former, seen


def test_place_check_flags_unchanged_by_the_faster_build(builds):
    model, fast, former, _ = builds
    assert fast.point_repeated.any() and not fast.point_repeated.all()
    np.testing.assert_array_equal(fast.point_repeated, former.point_repeated)
    for name in ("image_cluster", "view_cluster", "point_clusters", "point_images"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(former, name))


def test_lazy_look_alike_search_flags_as_searching_every_point(builds):
    """repetition.py skips the look-alike search of points whose neighbourhoods are decided
    without them: its look-alike flags are those of the definition, every point searched,
    and the repeated points are among them."""
    model, fast, *_ = builds
    views, starts = csr(model.view_point, np.arange(model.num_views), model.num_points)
    idx, d2 = fast.flann.knnSearch(fast.descriptors[views[starts[:-1]]], repetition.NEIGHBOURS,
                                   params={"checks": fast.params.nn_checks})  # fmt: skip
    xyz = model.xyz
    far = np.linalg.norm(xyz[model.view_point[idx]] - xyz[:, None], axis=2) > fast.place_radius
    direct = (far & (np.sqrt(d2) <= repetition.MAX_DISTANCE)).any(1)
    cv2.setRNGSeed(fast.params.cluster_seed)  # the 3D tree of the build
    tree = cv2.flann_Index(xyz.astype(np.float32), {"algorithm": 1, "trees": 1})
    k = repetition.SMOOTH_NEIGHBOURS
    near, _ = tree.knnSearch(xyz.astype(np.float32), k, params={"checks": 4 * k})
    flags = direct[near].mean(1) >= repetition.SMOOTH_SHARE
    cv2.setRNGSeed(fast.params.cluster_seed)
    lazy, _ = repetition.looks_alike(fast.flann, fast.descriptors, model.view_point,
                                     views[starts[:-1]], xyz, fast.place_radius,
                                     fast.params.nn_checks)  # fmt: skip
    np.testing.assert_array_equal(lazy, flags)
    assert fast.point_repeated.any() and not (fast.point_repeated & ~flags).any()


def test_v_nn_is_an_upper_bound_of_the_exact_distance(builds):
    model, fast, former, _ = builds
    members, starts = csr(fast.view_cluster, np.arange(model.num_views), CLUSTERS)
    big = int(np.argmax(np.diff(starts)))
    ids = members[starts[big] : starts[big + 1]]
    assert len(ids) > 4096  # the FLANN path
    sample = np.random.default_rng(0).choice(ids, 400, replace=False)
    desc, point = fast.descriptors, model.view_point
    exact, _ = exact_nearest(desc[sample], desc[ids], point[ids], point[sample])
    for index in (fast, former):
        assert np.all(index.view_nn_dist[sample] >= exact - 1e-3)
    assert np.isfinite(fast.view_nn_dist).all()


def test_build_reports_its_stages_as_one_bar(builds):
    *_, seen = builds
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    stages = list(dict.fromkeys(stage.split(":")[0] for stage, _ in seen))
    assert stages == ["clustering", "kd-trees", "v_NN per cluster", "repeated structure"]
    assert any(f"{CLUSTERS}/{CLUSTERS} clusters" in stage for stage, _ in seen)
