"""The constructed case of issue 11: one facade design at three places (``street.py``'s
three-places scene). A photo of the facade alone is ambiguous with all three places among
its candidates; a photo with unique context at each place should be localized there."""

from pathlib import Path

import numpy as np
import pytest

from cwloc.model.camera import pose_errors, qvec_to_rotmat, read_intrinsics_file
from cwloc.params import LocalizeParams

REPO = Path(__file__).resolve().parents[2]

MAX_CENTER_ERROR, MAX_ANGLE = 0.5, 2.0  # m, degrees: a localized photo
# a candidate at a place (the places stand 12 m and more apart): a look-alikes' place is posed
# by a rigid map fitted to look-alike points, measured 0.2 m and 2.0° off here
CANDIDATE_CENTER_ERROR, CANDIDATE_ANGLE = 1.0, 5.0


@pytest.fixture(scope="module")
def three():
    from cwloc.localizer import Localizer
    from cwloc_scenes.street import three_places_scene

    scene = three_places_scene(REPO / ".cache" / "scenes")
    return scene, Localizer.open(scene.root), read_intrinsics_file(scene.intrinsics_file)


def _pose(p):
    return np.hstack([p.R, p.t[:, None]])


def _near(estimate, truth, center=MAX_CENTER_ERROR, angle=MAX_ANGLE) -> bool:
    dc, dr = pose_errors(estimate, truth)
    return dc < center and dr < angle


@pytest.mark.parametrize("method", ["cw", "global"])
def test_the_facade_alone_is_ambiguous_with_all_three_places(three, method):
    scene, loc, intr = three
    (p,) = [p for p in scene.photos if p.kind == "no_context"]
    assert len(p.places) == 3
    r = loc.localize(scene.path(p), LocalizeParams(method=method), intr[p.name])
    assert r.status == "ambiguous", (r.status, r.reason)
    poses = [np.hstack([qvec_to_rotmat(np.array(c["qvec"])), np.c_[c["tvec"]]])
             for c in r.candidates]  # fmt: skip
    for k, place in enumerate(p.places):
        near = [_near(c, _pose(place), CANDIDATE_CENTER_ERROR, CANDIDATE_ANGLE) for c in poses]
        assert any(near), f"place {k} is not a candidate"


@pytest.mark.xfail(
    reason="measured on this scene: the context photos of places 0 and 2 come back ambiguous "
    "(true place among the candidates): the 32-image model holds 20 and 4 unique points in "
    "their frames, too few for the decision at its false-alarm rate (issue 11 report)",
    strict=False,
)
def test_a_context_photo_at_each_place_is_localized_there(three):
    scene, loc, intr = three
    context = [p for p in scene.photos if p.kind == "context"]
    assert sorted(p.true_place for p in context) == [0, 1, 2]
    for p in context:
        r = loc.localize(scene.path(p), LocalizeParams(), intr[p.name])
        assert r.status == "localized", (p.name, r.status, r.reason)
        assert _near(r.cam_from_world, _pose(p.pose)), p.name


def test_no_photo_of_the_three_places_is_localized_wrongly(three):
    scene, loc, intr = three
    for method in ("cw", "global", "p2f", "vfgf"):
        for p in scene.photos + scene.negatives:
            r = loc.localize(scene.path(p), LocalizeParams(method=method), intr[p.name])
            if p.kind == "negative":
                assert r.status == "not_localized", (method, p.name, r.status)
            elif r.status == "localized":
                assert _near(r.cam_from_world, _pose(p.pose)), (method, p.name)
