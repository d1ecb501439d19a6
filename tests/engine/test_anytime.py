"""Anytime resolution (photo/passes.py): coarse SIFT first, finer passes only when it fails;
JPEG DCT-reduced decoding; the CUDA SIFT fallback to the CPU."""

import json
import logging
import struct

import cv2
import numpy as np
import pycolmap
import pytest

from cwloc.model.camera import pose_errors
from cwloc.params import LocalizeParams
from cwloc.photo.passes import sift_passes
from cwloc.photo.read import extract_gray, open_photo, read_photo, sift_device

# DCT scaling averages each r × r block in the frequency domain: against the block mean of the
# full decode, measured on a 6 MP photo of sceaux_castle and on a generated query
# (r = 2, 4, 8) a mean absolute difference of 0.22–0.26 grey levels, at most 3.8
DCT_MEAN_TOLERANCE, DCT_MAX_TOLERANCE = 0.5, 4.0


def test_coarse_pass_accepted_on_an_easy_photo(scene, localizer, intrinsics):
    """The tests' 640 px photos at half size (they are no larger than the default coarse
    size, so by default they get COLMAP's pass alone)."""
    q = scene.queries[0]
    result = localizer.localize(q, LocalizeParams(coarse_image_size=320), intrinsics[q.name])
    assert result.localized
    assert len(result.passes) == 1, result.passes  # the finer pass was never paid for
    first = result.passes[0]
    assert first["first_octave"] == 0 and first["image_size"] == result.image_size
    assert first["status"] == "localized" and first["features"] == result.counts["features"]
    doc = json.loads(json.dumps(result.to_json()))
    assert doc["image_size"] == result.image_size and doc["passes"] == result.passes
    for key in ("sift_seconds", "seconds", "cpu_seconds", "features", "reduction", "device"):
        assert key in doc["passes"][0]


def test_full_resolution_refinement_of_a_coarse_pose(scene, localizer, intrinsics):
    """A pose accepted from the half-size pass is refined on SIFT in crops of the full photo
    (photo/refine.py): most of its inliers are then new, full-resolution features, and its
    centre error is no larger than the coarse pose's."""
    q, camera = scene.queries[0], intrinsics[scene.queries[0].name]
    coarse = localizer.localize(q, LocalizeParams(coarse_image_size=320, refine_megapixels=0),
                                camera)  # fmt: skip
    fine = localizer.localize(q, LocalizeParams(coarse_image_size=320), camera)
    assert coarse.localized and fine.localized and len(fine.passes) == 1
    assert coarse.refinement == {} and "refinement" in fine.timings
    done = fine.refinement
    assert done["crops"] > 0 and done["octave"] == 0  # 640 px: twice the pass's 320 px
    assert done["inliers"] == fine.num_inliers > coarse.num_inliers
    assert done["full_resolution_inliers"] > fine.num_inliers / 2
    known = {tuple(xy) for xy in np.round(coarse.inlier_xy, 3)}
    new = [tuple(xy) not in known for xy in np.round(fine.inlier_xy, 3)]
    assert sum(new) == done["full_resolution_inliers"], done  # the rest: coarse inliers
    assert json.loads(json.dumps(fine.to_json()))["refinement"] == done
    truth = scene.gt_pose(q.name)
    error = pose_errors(fine.cam_from_world, truth)[0]
    assert error <= pose_errors(coarse.cam_from_world, truth)[0]


def test_escalation_when_the_coarse_pass_fails(scene, localizer, intrinsics):
    """A 48 px coarse pass holds too few features; the passes double below the photo's size
    and then take COLMAP's pass, until one localizes, carrying the earlier passes' matches."""
    q = scene.queries[0]
    params = LocalizeParams(coarse_image_size=48)
    result = localizer.localize(q, params, intrinsics[q.name])
    sizes = [(p["image_size"], p["first_octave"]) for p in result.passes]
    side = max(cv2.imread(str(q)).shape[:2])
    assert sizes == [(48, 0), (96, 0), (192, 0), (384, 0), (side, -1)][: len(sizes)]
    assert result.passes[0]["status"] != "localized"
    assert result.localized and result.passes[-1]["status"] == "localized"
    assert all(p["status"] != "localized" for p in result.passes[:-1])
    assert result.image_size == result.passes[-1]["image_size"]
    assert "reused_matches" in result.counts
    assert result.timings["features"] == pytest.approx(
        sum(p["sift_seconds"] for p in result.passes), rel=1e-3, abs=1e-5
    )


def test_passes_off_is_the_single_colmap_pass(scene):
    params = LocalizeParams(coarse_image_size=0)
    assert [(p.max_image_size, p.first_octave) for p in sift_passes(params, 3072)] == [(3200, -1)]
    default = sift_passes(LocalizeParams(), 3072)
    assert [(p.max_image_size, p.first_octave) for p in default] == [
        (1024, 0), (2048, 0), (3200, -1),
    ]  # fmt: skip
    for side in (640, 1024):  # no larger than the coarse size: nothing to downscale
        assert [
            (p.max_image_size, p.first_octave) for p in sift_passes(LocalizeParams(), side)
        ] == [(3200, -1)]


def _exif_jpeg(gray: np.ndarray, orientation: int, path) -> None:
    """A JPEG with an EXIF block whose IFD0 holds only the orientation tag."""
    ok, data = cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1)
    tiff += struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(">I", 0)
    app1 = b"Exif\x00\x00" + tiff
    segment = b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1
    path.write_bytes(data[:2].tobytes() + segment + data[2:].tobytes())


@pytest.mark.parametrize("orientation", [1, 6])
def test_dct_reduced_decode_equals_a_block_resize(scene, tmp_path, orientation):
    gray = cv2.imread(str(scene.queries[0]), cv2.IMREAD_GRAYSCALE)
    path = tmp_path / "q.jpg"
    _exif_jpeg(gray, orientation, path)
    photo, full = open_photo(path), read_photo(path)
    assert (photo.width, photo.height) == (full.width, full.height)
    if orientation == 6:
        assert (photo.width, photo.height) == (gray.shape[0], gray.shape[1])
    decoded = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).astype(np.float64)  # oriented
    assert photo.reduction(200) == 2 and photo.reduction(100) == 4 and photo.reduction(600) == 1
    whole, r = photo.downscaled(600)  # no reduction fits: the full decode, COLMAP's reader
    assert r == 1 and np.array_equal(whole, full.gray)
    for size in (200, 100, 50):
        reduced, r = photo.downscaled(size)
        h, w = reduced.shape
        assert (h, w) == (-(-photo.height // r), -(-photo.width // r))
        pad = np.pad(decoded, ((0, h * r - decoded.shape[0]), (0, w * r - decoded.shape[1])),
                     mode="edge")  # fmt: skip
        block = pad.reshape(h, r, w, r).mean((1, 3))
        diff = np.abs(reduced - block)
        assert diff.mean() <= DCT_MEAN_TOLERANCE and diff.max() <= DCT_MAX_TOLERANCE, (r, diff)


@pytest.mark.skipif(pycolmap.has_cuda, reason="a CUDA build: the CPU fallback is not taken")
def test_cuda_sift_falls_back_to_the_cpu(scene, caplog):
    gray = read_photo(scene.queries[0]).gray
    assert sift_device("auto") == "cpu"
    with caplog.at_level(logging.WARNING, logger="cwloc.photo.read"):
        assert sift_device("cuda", 1024, 0) == "cpu"
        got = extract_gray(gray, 1024, 0, 3200, "cuda")
    assert any("CUDA SIFT unavailable" in r.message for r in caplog.records)
    ref = extract_gray(gray, 1024, 0, 3200, "cpu")
    assert len(ref.xy) > 100
    assert np.array_equal(got.xy, ref.xy) and np.array_equal(got.descriptors, ref.descriptors)
