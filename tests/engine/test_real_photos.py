"""Real photos (the shared datasets sacre_coeur, sceaux_castle, south_building, fox) by
leave-one-out: a COLMAP model of a few photos (built once, cached in .cache/real), the same
model without one photo, that photo localized and compared with its pose in the full model.
Skipped when a dataset is absent. Errors are relative to the scene extent (no metric scale).

Bounds are a few times the errors measured here (see each subset's comment); the full
leave-one-out of every photo is the benchmark's (README, "Real photos")."""

from dataclasses import dataclass

import numpy as np
import pycolmap
import pytest
from conftest import DATASETS

from cwloc.localizer import Localizer
from cwloc.model.camera import Intrinsics, pose_errors
from cwloc.params import LocalizeParams
from cwloc_scenes.holdout import hold_out, scene_extent


@dataclass(frozen=True)
class Subset:
    dataset: str
    photos: tuple[str, ...]  # the photos of the model (empty: all)
    held: tuple[str, ...]  # held out one at a time
    max_image_size: int | None  # SIFT of the model and of the queries (None: COLMAP's 3200)
    known: tuple[float, float]  # bounds with the model's focal: centre / extent, degrees
    estimated: tuple[float, float]  # bounds with the focal estimated in RANSAC
    focal: float  # bound on |estimated focal / the model's focal - 1|
    estimate_fails: str = ""  # why estimating the focal is known to miss ``estimated``
    unregistered: int = 0  # photos COLMAP left out of the model (measured): at most these
    build_varies: str = ""  # why a fresh build of the model is known to miss the bounds


# Bounds ≈ 3x the largest error measured over every photo of the subset held out in turn
# (pycolmap 4.2.1, 2026-12-16, issue 15): "measured" below is that maximum. The estimated
# bounds ("estimated", "focal") were measured again after the poses were refined on the
# place check's guided matches (03f5c49), on three builds of each model (pycolmap's
# mapping is not bit-reproducible). south_building's catch a P4Pf pose whose focal is not
# refined (``refine_focal_length`` False in verify/pose.py): its photos are then 0.30-0.60 %
# of the extent off, 0.05-0.12°, their focal 0.56-0.98 % off; all three bounds fail
# (sacre_coeur's worst photo goes from 1.2 to 4.8 %: just past its bound, 4.5 %, which
# is 2.6x the 1.7 % one build measures; no margin to count on).
SOUTH_WINGS = ("img000064.jpg", "img000076.jpg")  # in front of the west and the east wing
# south_building's twin wings do not confuse SIFT here: with the place check off, both
# photos, and crops of each to its wing alone (pediment, door, windows), are localized at
# their own wing by cw, global, p2f and vfgf (at 1/4 scale too: cw, global; measured
# 2026-12-16), as the benchmark's "no place check" row shows (26 / 26): no break of the
# place check can fail a test of them, so they have none of their own. The other wing is 86 %
# of the extent away: their leave-one-out bounds (0.1 %) fail a pose there.
SUBSETS = {
    s.dataset: s
    for s in (
        # all 10 photos (≤ 1083 px); measured: known ≤ 0.15 % (median 0.027 %), 0.024°;
        # estimated ≤ 1.71 %, 0.080°, focal ≤ 0.64 % (3 builds)
        Subset("sacre_coeur", (), ("02928139_3448003521.jpg", "03903474_1471484089.jpg",
               "10265353_3838484249.jpg", "17295357_9106075285.jpg", "32809961_8274055477.jpg",
               "44120379_8371960244.jpg"), None, (0.0045, 0.075), (0.045, 0.2), 0.02),
        # measured: known ≤ 0.037 %, 0.017°; estimated 6.6-21 %, 0.04-0.16° (focal 5-15 %
        # too long: the façade is nearly planar, focal and distance trade off)
        Subset("sceaux_castle", tuple(f"100_{i}.JPG" for i in range(7101, 7107)),
               ("100_7102.JPG", "100_7105.JPG"), 1024, (0.001, 0.05), (0.04, 1.5), 0.05,
               "P4Pf on the nearly planar façade: focal 5-15 % too long, centre 7-21 %"),
        # 10 of the 11 registered (not img000057, the corner); measured: known ≤ 0.053 %,
        # 0.039°; estimated ≤ 0.034 %, 0.020°, focal ≤ 0.09 % (3 builds)
        Subset("south_building", tuple(f"img0000{i}.jpg" for i in (57, *range(60, 80, 2))),
               SOUTH_WINGS, 1024, (0.0015, 0.12), (0.001, 0.06), 0.003, unregistered=1),
        # measured: known ≤ 0.091 %, 0.078°; estimated ≤ 1.4 %, 0.49° (after 03f5c49, the
        # CI rehearsal's build: 0.72 %, 0.057°, focal 1.6 % short)
        Subset("fox", ("0012.jpg", "0014.jpg", "0018.jpg", "0019.jpg", "0021.jpg", "0022.jpg",
                       "0025.jpg", "0026.jpg"), ("0018.jpg", "0022.jpg"), 1024,
               (0.003, 0.25), (0.04, 1.5), 0.05,
               build_varies="pycolmap's mapping is not bit-reproducible: on a fresh clone (CI "
               "rehearsal, 2026-12-16) the rebuilt model put 0018.jpg 0.64 % of the extent off "
               "(0.091 % at most on the build the bounds were measured on); not yet understood"),
    )
}  # fmt: skip
# sceaux_castle's EXIF focal (2865 px) is 4 % shorter than the focal SfM refines (2983 px),
# so the centre moves along the axis: measured 4.2-4.6 %, 0.14-0.39°
EXIF_BOUNDS = (0.14, 1.2)


class Model:
    def __init__(self, subset: Subset, root):
        self.subset, self.root = subset, root
        self.images = DATASETS / subset.dataset / "images"
        self.rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
        self.extent = scene_extent(np.array([p.xyz for p in self.rec.points3D.values()]))
        self.by_name = {self.rec.image(i).name: self.rec.image(i) for i in self.rec.reg_image_ids()}

    def params(self, **kw) -> LocalizeParams:
        size = self.subset.max_image_size
        sift = {"max_image_size": size} if size else {}  # one pass, as the model's SIFT
        return LocalizeParams(**sift, coarse_image_size=0, **kw)

    def errors(self, result, name) -> tuple[float, float]:
        dc, dr = pose_errors(result.cam_from_world, self.by_name[name].cam_from_world().matrix())
        return dc / self.extent, dr


@pytest.fixture(scope="module", params=list(SUBSETS))
def model(request, real_model):
    subset = SUBSETS[request.param]
    images = DATASETS / subset.dataset / "images"
    if not images.is_dir():  # "all its photos" cannot be listed: skip, as real_model does
        pytest.skip(f"{images} not present (set CWLOC_DATASETS to the datasets folder)")
    photos = subset.photos or sorted(p.name for p in images.iterdir())
    return Model(subset, real_model(subset.dataset, list(photos), subset.max_image_size))


@pytest.fixture(scope="module")
def held_out(model, tmp_path_factory):
    """{name: Localizer of the model without that photo}."""
    out = {}
    for name in model.subset.held:
        image = model.by_name[name]
        ws = hold_out(model.root, image.image_id, tmp_path_factory.mktemp(model.subset.dataset))
        out[name] = Localizer.open(ws)
        assert name not in out[name].model.image_names
    return out


def test_the_subset_is_registered(model):
    """Every photo of the subset is registered but at most the ``unregistered`` ones measured
    (a fresh build's incremental mapping is not bit-reproducible: it may register one more)."""
    photos = model.subset.photos or model.by_name
    assert set(model.by_name) <= set(photos)
    assert len(model.by_name) >= len(photos) - model.subset.unregistered
    assert set(model.subset.held) <= set(model.by_name)


def _check(model, held_out, focal_mode, bounds):
    for name, loc in held_out.items():
        camera = Intrinsics.from_pycolmap(model.by_name[name].camera)
        given = camera if focal_mode == "known" else None
        r = loc.localize(model.images / name, model.params(focal_mode=focal_mode), given)
        assert r.localized, (name, r.status, r.reason)
        dc, dr = model.errors(r, name)
        assert dc < bounds[0] and dr < bounds[1], (name, dc, dr)
        if focal_mode == "estimate":  # the focal SfM refined for the photo in the full model
            assert r.focal_source == "estimated"
            assert abs(r.intrinsics.fx / camera.fx - 1) < model.subset.focal, (name, r.intrinsics)


def test_leave_one_out_with_the_known_focal(model, held_out, request):
    if model.subset.build_varies:
        request.applymarker(pytest.mark.xfail(strict=False, reason=model.subset.build_varies))
    _check(model, held_out, "known", model.subset.known)


def test_leave_one_out_with_the_focal_estimated(model, held_out, request):
    reason = model.subset.estimate_fails or model.subset.build_varies
    if reason:  # not strict: whether it misses depends on the build of the model
        request.applymarker(pytest.mark.xfail(strict=False, reason=reason))
    _check(model, held_out, "estimate", model.subset.estimated)


def test_focal_from_exif(model, held_out):
    """A photo with an EXIF focal (sceaux_castle: one Kodak Z612) and no intrinsics given is
    localized with that focal (``focal_source`` exif), as pycolmap reads it."""
    if model.subset.dataset != "sceaux_castle":
        pytest.skip("only sceaux_castle's photos carry EXIF")
    for name, loc in held_out.items():
        exif = pycolmap.infer_camera_from_image(model.images / name)
        assert exif.has_prior_focal_length
        r = loc.localize(model.images / name, model.params())  # focal_mode auto
        assert r.localized, (name, r.status, r.reason)
        assert r.focal_source == "exif"
        assert r.intrinsics.fx == pytest.approx(exif.mean_focal_length())
        dc, dr = model.errors(r, name)
        assert dc < EXIF_BOUNDS[0] and dr < EXIF_BOUNDS[1], (name, dc, dr)
