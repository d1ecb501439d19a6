"""Never a silent wrong camera: a reused facade seen alone is ambiguous between its two
places; seen with unique context it localizes at the right one."""

import math

import numpy as np
import pytest

from cwloc.model.camera import pose_errors, qvec_to_rotmat, read_intrinsics_file
from cwloc.params import LocalizeParams
from cwloc_scenes.synth import facade_only_views

MAX_CENTER_ERROR = 0.05


@pytest.fixture(scope="module")
def facade_views(scene, tmp_path_factory):
    """[(photo path, true cam_from_world)] of photos showing only a reused facade."""
    folder = tmp_path_factory.mktemp("facades")
    views = facade_only_views(scene.spec, folder, per_facade=1)
    return [(folder / name, _pose(p)) for name, p in views.items()]


def _pose(p):
    return np.hstack([p.R, p.t[:, None]])


def _candidate_pose(c):
    return np.hstack([qvec_to_rotmat(np.array(c["qvec"])), np.array(c["tvec"])[:, None]])


def test_facade_alone_is_ambiguous_with_both_places(scene, localizer, facade_views):
    camera = read_intrinsics_file(scene.intrinsics_file)[scene.queries[0].name]
    assert len(facade_views) == 4  # two reused facades, two copies each
    for photo, truth in facade_views:
        r = localizer.localize(photo, LocalizeParams(), camera)
        assert r.status == "ambiguous", (photo.name, r.status, r.reason)
        assert len(r.candidates) == 2
        errors = [pose_errors(_candidate_pose(c), truth)[0] for c in r.candidates]
        assert min(errors) < MAX_CENTER_ERROR, (photo.name, errors)  # the true place is one
        assert max(errors) > 10  # the other is the twin, tens of metres away
        level = math.log10(LocalizeParams().verify_alpha)
        for c in r.candidates:  # both explain the facade beyond chance, neither more
            assert c["repeated"]["support"] > c["repeated"]["expected"]
            assert c["repeated"]["log10_p"] < level  # at the decision's own level
            assert c["unique"]["log10_p"] > level
        assert r.margin > 0  # decades by which the deciding test passed its level


def test_unique_context_localizes_at_the_right_twin(scene, localizer):
    """Every query (the first ones look at a reused facade with unique context beside it)
    is localized at its true place — none ambiguous, none at the twin."""
    intr = read_intrinsics_file(scene.intrinsics_file)
    for q in scene.queries:
        for seed in (0, 1):
            r = localizer.localize(q, LocalizeParams(seed=seed), intr[q.name])
            assert r.status == "localized", (q.name, r.status, r.reason)
            dc, _ = pose_errors(r.cam_from_world, scene.gt_pose(q.name))
            assert dc < MAX_CENTER_ERROR, (q.name, seed, dc)


@pytest.mark.parametrize("method", ["cw", "global"])
def test_no_photo_localized_at_a_wrong_twin(scene, localizer, facade_views, method):
    """The queries (a reused facade with unique context) are localized at their true place;
    a facade seen alone is ambiguous or not localized, never localized at the twin."""
    intr = read_intrinsics_file(scene.intrinsics_file)
    camera = intr[scene.queries[0].name]
    for q in scene.queries:
        r = localizer.localize(q, LocalizeParams(method=method), camera)
        assert r.status == "localized", (q.name, r.status, r.reason)
        assert pose_errors(r.cam_from_world, scene.gt_pose(q.name))[0] < MAX_CENTER_ERROR, q.name
    for photo, truth in facade_views:
        r = localizer.localize(photo, LocalizeParams(method=method), camera)
        if r.status == "localized":
            assert pose_errors(r.cam_from_world, truth)[0] < MAX_CENTER_ERROR, photo.name
