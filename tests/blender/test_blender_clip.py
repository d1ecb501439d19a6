"""Issue 16 in Blender (bpy module): Localize Clip makes one camera keyframed per frame whose
animation, evaluated at the scene frames, is the CLI's pose of each frame; its background is
the clip (an image sequence, or a MovieClip for a movie) and the scene's frame range and
rate are the clip's; one lens for one camera, the lens keyframed when the focal changes;
headless through ``blender -c cwloc clip`` (the registered command's entry)."""

import json
from pathlib import Path

import bpy
import cv2
import numpy as np
import pytest

from cwloc.model.camera import Intrinsics, pose_errors, read_pose_file
from cwloc_addon.camera import cam_from_world_of, pinhole_intrinsics, pinhole_settings
from cwloc_addon.clip_op import FRAME_STATUS

REPO = Path(__file__).resolve().parents[2]
FRAMES = 5


@pytest.fixture(scope="module")
def walk():
    from cwloc_scenes.clips import ClipSpec, clip_scene
    from cwloc_scenes.street import THREE_PLACES, three_places_scene

    scene = three_places_scene(REPO / ".cache" / "scenes")
    spec = ClipSpec(THREE_PLACES, "walk", frames=FRAMES, width=400, height=300, focal=350.0)
    return scene, clip_scene(spec, REPO / ".cache" / "clips")


def _model_pose(cam, frame: int) -> np.ndarray:
    bpy.context.scene.frame_set(frame)
    local = cam.parent.matrix_world.inverted() @ cam.matrix_world
    return cam_from_world_of(np.array(local))


def _localize_clip(blank_blend, scene, clip, source: Path, tmp_path) -> bpy.types.Object:
    assert bpy.ops.cwloc.import_model(directory=str(scene.root)) == {"FINISHED"}
    camera = tmp_path / "camera.txt"
    camera.write_text(clip.intrinsics_line() + "\n")
    settings = blank_blend.scene.cwloc
    settings.intrinsics_file = str(camera)
    settings.cache_dir = str(tmp_path / "cache")
    assert bpy.ops.cwloc.localize_clip(filepath=str(source), fps=12.0) == {"FINISHED"}
    return blank_blend.scene.camera


def test_clip_camera_animation_is_the_cli_poses(blank_blend, walk, tmp_path):
    from cwloc.cli import main

    scene, clip = walk
    cam = _localize_clip(blank_blend, scene, clip, clip.pattern.parent, tmp_path)
    poses = tmp_path / "poses.txt"
    (tmp_path / "cam.txt").write_text(clip.intrinsics_line() + "\n")
    args = ["-q", "clip", str(scene.root), str(clip.pattern), "--fps", "12", "--intrinsics",
            str(tmp_path / "cam.txt"), "--poses", str(poses)]  # fmt: skip
    assert main(args) == 0
    cli = read_pose_file(poses)
    assert len(cli) == FRAMES
    for k, (name, pose) in enumerate(cli.items()):
        got = _model_pose(cam, k + 1)
        assert np.abs(got[:, :3] - pose[:, :3]).max() < 1e-4, name
        assert np.linalg.norm(got[:, 3] - pose[:, 3]) < 1e-3, name
    s = blank_blend.scene
    assert (s.frame_start, s.frame_end, s.render.fps / s.render.fps_base) == (1, FRAMES, 12)
    bg = cam.data.background_images[0]
    assert bg.source == "IMAGE" and bg.image.source == "SEQUENCE"
    assert bg.image_user.frame_duration == FRAMES
    status = cam[FRAME_STATUS].to_dict()
    assert status == {str(k): "localized" for k in range(1, FRAMES + 1)}
    doc = json.loads(bpy.context.window_manager.cwloc.last_results)
    assert doc["counts"]["tracked"] == FRAMES - 1
    assert cam.data.animation_data is None  # one camera given: one lens, not keyframed


def test_a_movie_clip_is_the_background(blank_blend, walk, tmp_path):
    scene, clip = walk
    movie = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(movie), cv2.VideoWriter_fourcc(*"MJPG"), 12.0, (400, 300))
    for i in range(FRAMES):
        writer.write(cv2.imread(str(clip.root / "frames" / f"frame_{i:04d}.png")))
    writer.release()
    cam = _localize_clip(blank_blend, scene, clip, movie, tmp_path)
    bg = cam.data.background_images[0]
    assert bg.source == "MOVIE_CLIP" and Path(bpy.path.abspath(bg.clip.filepath)) == movie
    s = blank_blend.scene
    assert (s.frame_start, s.frame_end) == (1, FRAMES)
    assert cam.animation_data is not None and cam.animation_data.action is not None


ZOOM = 0.1  # frame k of the zoomed clip: the walk's frame magnified 1 + ZOOM·k about its centre
# A facade is nearly a plane: its P4Pf focal trades off with the camera's distance. Measured on
# these 5 frames: focal within 3 % of the truth, centre within 0.33 m, rotation within 0.4°
# (each frame cold with its focal estimated: 1.4 %, 0.16 m). A 3 % focal error at ~10 m is
# 0.3 m, so the 0.25 m is for a known focal; here 5 % and 0.5 m, the zoom's steps 10 %.
FOCAL_REL, CENTRE_M = 0.05, 0.5


def test_headless_clip_of_a_zoom_keyframes_the_lens(blank_blend, walk, tmp_path):
    """``blender -c cwloc clip … --zoom --focal-mode estimate`` on the walk digitally zoomed
    (frame k magnified by s = 1 + ZOOM·k about the principal point: a pinhole of focal
    350·s): every frame keeps its own P4Pf focal, the camera's lens is keyframed and, at
    each scene frame, is that focal; the focal follows the zoom, the poses the truth."""
    from cwloc_addon import headless

    scene, clip = walk
    frames = tmp_path / "zoom"
    frames.mkdir()
    for k in range(FRAMES):
        image = cv2.imread(str(clip.root / "frames" / f"frame_{k:04d}.png"))
        h, w = image.shape[:2]
        s = 1 + ZOOM * k  # OpenCV's pixel k is COLMAP's k + 0.5: the centre stays put
        warp = np.array([[s, 0, (1 - s) * (w / 2 - 0.5)], [0, s, (1 - s) * (h / 2 - 0.5)]])
        cv2.imwrite(str(frames / f"frame_{k:04d}.png"), cv2.warpAffine(image, warp, (w, h)))
    out, poses, blend = tmp_path / "clip.json", tmp_path / "poses.txt", tmp_path / "clip.blend"
    rc = headless.command(["clip", str(scene.root), str(frames / "frame_%04d.png"), "--fps",
                           "12", "--zoom", "--focal-mode", "estimate", "--cache-dir",
                           str(tmp_path / "cache"), "--out", str(out), "--poses", str(poses),
                           "--save", str(blend)])  # fmt: skip
    assert rc == 0 and blend.is_file()
    doc = json.loads(out.read_text())
    assert doc["intrinsics"] is None and doc["focal_source"] == "estimated"
    # a frame whose focal (and so its distance) is off the others' may be an outlier of the
    # path: interpolated, with the focal interpolated too
    assert {f["status"] for f in doc["frames"]} <= {"localized", "interpolated"}
    # Some frames tracked, so a tracked frame's own focal is checked below. Not all of them:
    # the focal trades off with distance, and on one index build (main, d17aed7) frames 2 and 3
    # tracked 0.58 / 0.67 m from the last frame in 1/12 s, beyond the 5 m/s bound, so they
    # went cold (2 tracked of 4; 4 of 4 on another build).
    assert doc["counts"]["tracked"] >= 1
    cam = bpy.context.scene.camera
    assert cam.data.animation_data.action is not None
    lines = read_pose_file(poses)
    truth = clip.poses()
    focals = []
    for k, f in enumerate(doc["frames"]):
        intr = Intrinsics.from_dict(f["intrinsics"])
        focals.append(intr.fx)
        assert intr.fx == pytest.approx(350.0 * (1 + ZOOM * k), rel=FOCAL_REL), f["name"]
        bpy.context.scene.frame_set(k + 1)
        lens = pinhole_settings(pinhole_intrinsics(intr)).lens
        assert cam.data.lens == pytest.approx(lens, abs=1e-4), f["name"]
        got = _model_pose(cam, k + 1)
        assert np.abs(got - lines[f["name"]]).max() < 1e-3, f["name"]
        dc, dr = pose_errors(lines[f["name"]], truth[k])
        assert dc < CENTRE_M and dr < 2.0, (f["name"], dc, dr)
    assert np.all(np.diff(focals) > 0)
