"""Issue 16: a generated clip (five small frames walking past a facade of the three-places
scene, with exact ground truth) localized frame by frame: the first cold, the rest tracked
from the previous pose; the CLI's one pose line per frame and its JSON; a movie file read
with its timestamps, and its focal from its QuickTime metadata."""

import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from cwloc.model.camera import parse_intrinsics_line, pose_errors, read_pose_file

REPO = Path(__file__).resolve().parents[2]
MAX_CENTER_ERROR, MAX_ANGLE = 0.25, 2.0  # m, degrees: the per-frame target


@pytest.fixture(scope="module")
def walk():
    """(scene, clip): five 400×300 frames at 12 fps, cached in .cache/clips."""
    from cwloc_scenes.clips import ClipSpec, clip_scene
    from cwloc_scenes.street import THREE_PLACES, three_places_scene

    scene = three_places_scene(REPO / ".cache" / "scenes")
    spec = ClipSpec(THREE_PLACES, "walk", frames=5, width=400, height=300, focal=350.0)
    return scene, clip_scene(spec, REPO / ".cache" / "clips")


def test_clip_frames_tracked_from_the_first_and_pose_lines(walk, tmp_path):
    from cwloc.cli import main

    scene, clip = walk
    cam = tmp_path / "camera.txt"
    cam.write_text(clip.intrinsics_line() + "\n")
    poses, out = tmp_path / "poses.txt", tmp_path / "clip.json"
    rc = main(["clip", str(scene.root), str(clip.pattern), "--fps", "12", "--intrinsics",
               str(cam), "--poses", str(poses), "--out", str(out)])  # fmt: skip
    assert rc == 0
    doc = json.loads(out.read_text())
    frames = doc["frames"]
    assert [f["name"] for f in frames] == [f"frame_{i:06d}" for i in range(5)]
    assert [f["status"] for f in frames] == ["localized"] * 5
    assert frames[0]["source"] == "cold" and all(f["source"] == "track" for f in frames[1:])
    assert doc["counts"]["tracked"] == 4
    lines = read_pose_file(poses)
    assert list(lines) == [f["name"] for f in frames]
    truth = clip.poses()
    for f, gt in zip(frames, truth, strict=True):
        dc, dr = pose_errors(lines[f["name"]], gt)
        assert dc < MAX_CENTER_ERROR and dr < MAX_ANGLE, (f["name"], dc, dr)
        assert np.allclose(lines[f["name"]][:, 3], f["tvec"], atol=1e-6)
        # the inliers are within RANSAC's 6 px of the frame's own pose; the smoothed pose
        # must still explain them (it follows the frame, it does not blur it away)
        assert f["reprojection_before"] < 6.0 and f["reprojection_after"] < 6.0
    assert abs(frames[4]["time"] - 4 / 12) < 1e-9


def _movie(clip, path: Path, fourcc: str) -> Path:
    """The clip's five frames as a 12 fps movie (OpenCV's writer, codec ``fourcc``)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 12.0, (400, 300))
    for i in range(5):
        writer.write(cv2.imread(str(clip.root / "frames" / f"frame_{i:04d}.png")))
    writer.release()
    return path


def test_a_movie_is_read_with_its_timestamps(walk, tmp_path):
    from cwloc.clip.read import open_clip
    from cwloc.params import ClipParams

    _, clip = walk
    movie = _movie(clip, tmp_path / "walk.avi", "MJPG")
    opened = open_clip(movie, ClipParams(frame_step=2))
    assert (opened.kind, opened.count, opened.width, opened.height) == ("movie", 5, 400, 300)
    assert opened.fps == pytest.approx(12.0)
    read = list(opened.frames())
    assert [f.index for f, _ in read] == [0, 2, 4]
    assert [f.name for f, _ in read] == ["frame_000000", "frame_000002", "frame_000004"]
    times = [f.time for f, _ in read]
    assert times == pytest.approx([0, 2 / 12, 4 / 12], abs=1e-3)
    assert all(g.shape == (300, 400) and g.dtype == np.uint8 for _, g in read)
    camera = parse_intrinsics_line(clip.intrinsics_line())[1]
    assert (camera.width, camera.height) == (400, 300)


def _atom(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I4s", 8 + len(payload), kind) + payload


def _add_focal_35mm(movie: Path, text: str) -> None:
    """Apple's track-level metadata (QuickTime File Format: a ``meta`` atom with an ``mdta``
    handler, ``keys`` and ``ilst``) holding the 35 mm-equivalent focal as UTF-8 ``text``,
    added to the movie's first track (its ``moov`` is the file's last atom, so no media
    offset moves)."""
    data = bytearray(movie.read_bytes())
    pos = 0
    while struct.unpack_from(">4s", data, pos + 4)[0] != b"moov":
        pos += struct.unpack_from(">I", data, pos)[0]
    assert pos + struct.unpack_from(">I", data, pos)[0] == len(data)
    trak = data.index(b"trak", pos) - 4
    key = b"com.apple.quicktime.camera.focal_length.35mm_equivalent"
    meta = _atom(b"meta", _atom(b"hdlr", bytes(8) + b"mdta" + bytes(13))
                 + _atom(b"keys", bytes(4) + struct.pack(">I", 1) + _atom(b"mdta", key))
                 + _atom(b"ilst", _atom(struct.pack(">I", 1), _atom(
                     b"data", struct.pack(">I", 1) + bytes(4) + text.encode()))))  # fmt: skip
    end = trak + struct.unpack_from(">I", data, trak)[0]
    data[end:end] = meta
    for at in (pos, trak):  # the enclosing atoms grow by the meta atom
        struct.pack_into(">I", data, at, struct.unpack_from(">I", data, at)[0] + len(meta))
    movie.write_bytes(bytes(data))


def test_a_movie_focal_from_its_metadata(walk, tmp_path):
    """An MP4 (OpenCV's writer: no focal in it) given Apple's 35 mm-equivalent focal: 30.29 mm
    on a 400×300 frame is 30.29 × 500 / 43.27 = 350.0 px, the clip's camera, source metadata."""
    from cwloc.cli import main
    from cwloc.clip.read import open_clip

    scene, clip = walk
    movie = _movie(clip, tmp_path / "walk.mp4", "mp4v")
    assert open_clip(movie).intrinsics is None
    _add_focal_35mm(movie, "30.29mm")
    opened = open_clip(movie)
    assert opened.intrinsics.fx == pytest.approx(350.0, abs=0.1)
    assert (opened.intrinsics.cx, opened.intrinsics.cy) == (200, 150)
    assert len(list(opened.frames())) == 5  # OpenCV still decodes every frame
    out = tmp_path / "clip.json"
    assert main(["clip", str(scene.root), str(movie), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["focal_source"] == "metadata"
    assert doc["intrinsics"]["params"][0] == pytest.approx(350.0, abs=0.1)
    assert [f["status"] for f in doc["frames"]] == ["localized"] * 5
