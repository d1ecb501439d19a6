"""The synthetic scene: model quality, exact ground truth, determinism and caching."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from cwloc_scenes import synth

SMALL = synth.SceneSpec(
    seed=3, num_facades=4, reused_facades=1, num_model_images=16, num_queries=3, num_negatives=1
)
TINY = synth.SceneSpec(
    seed=5,
    num_facades=2,
    reused_facades=0,
    num_model_images=6,
    num_queries=1,
    num_negatives=1,
    width=320,
    height=240,
    focal=260.0,
    name="tiny",
)


@pytest.fixture(scope="session")
def scene(tmp_path_factory) -> synth.Scene:
    return synth.generate_scene(tmp_path_factory.mktemp("synth") / "small", SMALL)


@pytest.fixture(scope="session")
def model(scene) -> pycolmap.Reconstruction:
    return pycolmap.Reconstruction(scene.sparse)


def _grey(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).astype(np.float32)


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / (np.sqrt((a * a).sum() * (b * b).sum()) + 1e-9))


def _patch(img: np.ndarray, xy: np.ndarray, r: int, step: float = 1.0) -> np.ndarray | None:
    """(2r+1)^2 bilinear samples spaced `step` px around COLMAP image point xy (None near edges)."""
    reach = r * step + 2
    if not (reach <= xy[0] < img.shape[1] - reach and reach <= xy[1] < img.shape[0] - reach):
        return None
    offsets = np.arange(-r, r + 1, dtype=np.float32) * step
    mx = np.float32(xy[0] - 0.5) + offsets[None, :].repeat(2 * r + 1, 0)
    my = np.float32(xy[1] - 0.5) + offsets[:, None].repeat(2 * r + 1, 1)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR)


def test_layout_files(scene):
    assert len(list(scene.images_dir.glob("*.png"))) == SMALL.num_model_images
    assert [p.name for p in scene.queries] == ["q0.png", "q1.png", "q2.png"]
    assert all(p.exists() for p in scene.queries + scene.negatives)
    assert scene.database.exists() and (scene.sparse / "points3D.bin").exists()
    lines = scene.intrinsics_file.read_text().split("\n")
    name, model_name, w, h, *params = lines[0].split()
    assert (name, model_name, int(w), int(h)) == ("q0.png", "PINHOLE", 640, 480)
    assert [float(p) for p in params] == [520.0, 520.0, 320.0, 240.0]
    assert set(scene.gt_poses) == {p.name for p in scene.queries}
    for R, t in scene.gt_poses.values():
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
        assert abs((-R.T @ t)[2] - synth.CAMERA_HEIGHT) < 0.3  # camera centre at eye height


def test_model_quality(model):
    assert model.num_reg_images() == SMALL.num_model_images
    assert model.num_points3D() >= 2000
    assert model.compute_mean_reprojection_error() < 1.0
    lengths = np.array([p.track.length() for p in model.points3D.values()])
    assert (lengths >= 2).all() and (lengths >= 3).mean() > 0.8


def test_model_poses_are_ground_truth(scene, model):
    gt = synth.read_poses(scene.root / "model_gt.txt")
    world = synth.build_world(SMALL)
    planned = synth.model_views(world, SMALL, SMALL.seed)
    names = synth.image_names(SMALL)[0]
    assert len(gt) == len(model.images) == len(names)
    for image in model.images.values():
        R, t = gt[image.name]
        pose = image.cam_from_world()
        assert np.allclose(pose.rotation.matrix(), R, atol=1e-9)
        assert np.allclose(pose.translation, t, atol=1e-9)
        p = planned[names.index(image.name)]
        assert np.allclose(p.R, R, atol=1e-9) and np.allclose(p.t, t, atol=1e-9)


def test_points_lie_on_facades(model):
    xyz = np.array([p.xyz for p in model.points3D.values()])
    world = synth.build_world(SMALL)
    assert not synth.off_surface_points(world, xyz, tol=0.25).any()
    assert (~synth.off_surface_points(world, xyz, tol=0.05)).mean() > 0.9


def _similarity(model, image_id: int, R: np.ndarray, t: np.ndarray, point) -> float:
    """How alike a model view and the query see a point: direction cosine minus scale change."""
    image = model.images[image_id]
    a, b = point.xyz - image.projection_center(), point.xyz + R.T @ t
    cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    return cos - abs(np.log(np.linalg.norm(a) / np.linalg.norm(b)))


def test_query_gt_projects_to_same_texture(scene, model):
    """Model points projected with the GT pose land on the same texture as in a model image."""
    cam = model.cameras[1]
    model_imgs = {im.image_id: _grey(scene.images_dir / im.name) for im in model.images.values()}
    ids = list(model.points3D)
    xyz = np.array([model.points3D[i].xyz for i in ids])
    for q in scene.queries:
        R, t = scene.gt_poses[q.name]
        _, _, depth = synth.rerender(SMALL, q.name)
        qimg = _grey(q)
        pc = xyz @ R.T + t
        front = pc[:, 2] > 0.5
        uv = cam.img_from_cam(pc[front])
        scores = []
        for pid, xy, z in zip(np.array(ids)[front], uv, pc[front, 2], strict=True):
            ok = 0 <= xy[0] < qimg.shape[1] and 0 <= xy[1] < qimg.shape[0]
            if not ok or abs(depth[int(xy[1]), int(xy[0])] - z) > 0.05 * z:
                continue  # outside or occluded in the query
            point = model.points3D[int(pid)]
            el = max(
                point.track.elements, key=lambda e: _similarity(model, e.image_id, R, t, point)
            )
            image = model.images[el.image_id]
            z_model = (image.cam_from_world() * point.xyz)[2]
            mp = _patch(model_imgs[el.image_id], image.points2D[el.point2D_idx].xy, 5)
            qp = _patch(qimg, xy, 5, step=z_model / z)
            if mp is not None and qp is not None:
                scores.append(_ncc(qp, mp))
        assert len(scores) > 300, q.name
        assert np.median(scores) > 0.7, (q.name, np.median(scores))


def _localize(scene, model, path: Path):
    """Plain 1-NN ratio-test matching to the model, then P3P RANSAC; (pose, inliers)."""
    with pycolmap.Database.open(scene.database) as db:
        desc = {i: db.read_descriptors(i).data for i in model.images}
    points = list(model.points3D.values())
    d3 = np.float32(
        [desc[p.track.elements[0].image_id][p.track.elements[0].point2D_idx] for p in points]
    )
    xyz = np.array([p.xyz for p in points])
    extractor = pycolmap.FeatureExtractor.create(
        pycolmap.FeatureExtractionOptions(), pycolmap.Device.cpu
    )
    kps, d = extractor.extract(pycolmap.Bitmap.read(str(path), as_rgb=False))
    kp = np.array([[k.x, k.y] for k in kps])
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(np.float32(d.data), d3, k=2)
    good = np.array([(a.queryIdx, a.trainIdx) for a, b in knn if a.distance < 0.8 * b.distance])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.random_seed = 0
    res = pycolmap.estimate_and_refine_absolute_pose(
        kp[good[:, 0]], xyz[good[:, 1]], model.cameras[1], options
    )
    return (None, 0) if res is None else (res["cam_from_world"], res["num_inliers"])


def test_queries_localize_and_negatives_do_not(scene, model):
    errors = []
    for q in scene.queries:
        pose, _ = _localize(scene, model, q)
        R, t = scene.gt_poses[q.name]
        errors.append(
            np.inf if pose is None else np.linalg.norm(pose.inverse().translation + R.T @ t)
        )
    assert np.sum(np.array(errors) < 0.05) >= 2, errors  # a reused facade may fool plain matching
    for n in scene.negatives:
        _, inliers = _localize(scene, model, n)
        assert inliers < 20


def test_cache_reuses_complete_scene(scene):
    stamp = (scene.root / "scene.json").stat().st_mtime_ns
    again = synth.generate_scene(scene.root, SMALL)
    assert (scene.root / "scene.json").stat().st_mtime_ns == stamp  # not regenerated
    assert again.gt_poses.keys() == scene.gt_poses.keys()
    for k, (R, t) in again.gt_poses.items():
        assert np.array_equal(R, scene.gt_poses[k][0]) and np.array_equal(t, scene.gt_poses[k][1])
    assert synth.load_scene(scene.root).stats == scene.stats


def _pixels(scene: synth.Scene) -> dict[str, np.ndarray]:
    files = sorted(scene.images_dir.glob("*.png")) + scene.queries + scene.negatives
    return {f.name: cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files}


def _tracks(rec: pycolmap.Reconstruction) -> dict[int, tuple[list, np.ndarray]]:
    """{point3D id: (its track as sorted (image id, keypoint index), its xyz)}"""
    return {pid: (sorted((e.image_id, e.point2D_idx) for e in p.track.elements), p.xyz)
            for pid, p in rec.points3D.items()}  # fmt: skip


def test_determinism_and_regeneration(tmp_path):
    a = synth.generate_scene(tmp_path / "a", TINY)
    b = synth.generate_scene(tmp_path / "b", TINY)
    pa, pb = _pixels(a), _pixels(b)
    assert pa.keys() == pb.keys() and len(pa) == 8
    assert all(np.array_equal(pa[k], pb[k]) for k in pa)
    assert a.gt_file.read_text() == b.gt_file.read_text()
    ma, mb = pycolmap.Reconstruction(a.sparse), pycolmap.Reconstruction(b.sparse)
    # the same model: images numbered by name (not as the extraction's threads finish), the
    # two-view RANSAC and the triangulation seeded; the same points with the same tracks
    for m in (ma, mb):
        assert [m.images[i].name for i in sorted(m.images)] == synth.image_names(TINY)[0]
    ta, tb = _tracks(ma), _tracks(mb)
    assert len(ta) > 0 and ta.keys() == tb.keys()
    assert all(ta[k][0] == tb[k][0] for k in ta)
    assert np.allclose([ta[k][1] for k in ta], [tb[k][1] for k in ta], atol=1e-9, rtol=0)
    img, pose, _ = synth.rerender(TINY, "q0.png")
    assert np.array_equal(img, pa["q0.png"])
    assert np.allclose(pose.R, a.gt_poses["q0.png"][0], atol=1e-12)
    # different spec in the same folder: regenerated from scratch
    other = synth.SceneSpec(**{**TINY.__dict__, "seed": 6})
    c = synth.generate_scene(tmp_path / "a", other)
    assert json.loads((c.root / "scene.json").read_text())["key"] == other.key()
    assert not np.array_equal(_pixels(c)["q0.png"], pa["q0.png"])
    # incomplete folder: regenerated
    meta = json.loads((c.root / "scene.json").read_text())
    (c.root / "scene.json").write_text(json.dumps({**meta, "complete": False}))
    d = synth.generate_scene(tmp_path / "a", other)
    assert json.loads((d.root / "scene.json").read_text())["complete"] is True


def test_interrupted_run_leaves_nothing(tmp_path):
    def boom(stage: str, fraction: float) -> None:
        if stage == "features":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        synth.generate_scene(tmp_path / "x", TINY, progress=boom)
    assert list(tmp_path.iterdir()) == []


def test_refuses_to_replace_foreign_folder(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError):
        synth.generate_scene(tmp_path / "mine", TINY)
    assert (tmp_path / "mine" / "notes.txt").exists()
