"""Issue 16, what follows the clip's place decision (``cwloc.clip.run``), on the three-places
scene's walk (test_clip's five frames past a facade reused at three places), its first
frames showing the facade alone (the frame outside its bounding box painted flat grey), so
that each is ``ambiguous`` cold.

A facade alone is never decided by the pooled test (``test_clip_pool``), so here its
verdict is set to the true place (the hypothesis that starts nearest the frame's true pose,
the generator's ground truth); everything around it is the real pipeline (SIFT, the cold
localization, the tracker's guided matching and RANSAC, the stream):

- frames the cold pass does not localize after a decided run are tracked forwards from the
  decided pose (frames 0-2 the facade alone, then frames 3-4 as rendered, their cold
  localization made to fail: else frame 3 is localized cold and decides frames 0-2 by
  continuity), their cost that of the cold attempt and the tracking;
- a resumed clip (all five frames the facade alone) rebuilds its place decisions and poses:
  those of one run through."""

import json
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from cwloc.model.camera import parse_intrinsics_line, pose_errors, projection_center

REPO = Path(__file__).resolve().parents[2]
FPS = 12.0
FACADE_ONLY = 3  # the clip of the first test: frames 0-2 show the facade alone
MAX_CENTER_ERROR, MAX_ANGLE = 0.25, 2.0  # m, degrees: the per-frame target


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """(scene, {facade frames: the clip's folder}, its camera, the frames' true poses)."""
    from cwloc_scenes.clips import ClipSpec, clip_path, clip_scene
    from cwloc_scenes.street import THREE_PLACES, build_street, three_places_scene

    scene = three_places_scene(REPO / ".cache" / "scenes")
    spec = ClipSpec(THREE_PLACES, "walk", frames=5, width=400, height=300, focal=350.0)
    clip = clip_scene(spec, REPO / ".cache" / "clips")
    camera = parse_intrinsics_line(clip.intrinsics_line())[1]
    cam = camera.to_pycolmap()
    street = build_street(THREE_PLACES)
    _, aimed = clip_path(street, spec)
    corners = street.world.surfaces[aimed].corners()
    truth = clip.poses()
    images = [cv2.imread(str(clip.root / "frames" / f"frame_{i:04d}.png")) for i in range(5)]
    facade = []
    for image, gt in zip(images, truth, strict=True):
        quad = np.asarray(cam.img_from_cam(corners @ gt[:, :3].T + gt[:, 3]), np.float64)
        lo = np.clip(np.floor(quad.min(0)), 0, None).astype(int)
        hi = np.ceil(quad.max(0)).astype(int)
        outside = np.ones(image.shape[:2], bool)
        outside[lo[1] : hi[1], lo[0] : hi[0]] = False
        facade.append(np.where(outside[..., None], np.uint8(128), image))
    folders = {}
    for n in (FACADE_ONLY, len(images)):
        folders[n] = tmp_path_factory.mktemp(f"walk_facade_{n}")
        for i, image in enumerate(images):
            cv2.imwrite(str(folders[n] / f"frame_{i:04d}.png"), facade[i] if i < n else image)
    return scene, folders, camera, truth


@pytest.fixture
def decided_at_truth(walk, monkeypatch):
    """``pool.decide`` with its verdict set to the true place (the module docstring)."""
    from cwloc.clip import pool

    truth, decide = walk[3], pool.decide

    def at_truth(tracks, index, frames, runs, p):
        d = decide(tracks, index, frames, runs, p)
        centre = projection_center(truth[frames[0]])
        true = int(np.argmin([np.linalg.norm(projection_center(t[0].cam_from_world) - centre)
                              for t in tracks]))  # fmt: skip
        verdicts = ["decided" if h == true else "ruled out" for h in range(len(tracks))]
        return replace(d, decided=true, verdicts=verdicts)

    monkeypatch.setattr(pool, "decide", at_truth)


def _summary(decisions: list[dict]) -> list[tuple]:
    """Each run's frames, decided place, verdicts and unique support."""
    return [(d["frames"], d["decided"], [(h["verdict"], h["unique"]["support"],
             h["unique"]["predicted"]) for h in d["hypotheses"]]) for d in decisions]  # fmt: skip


def _decided(decisions: list[dict]) -> list[str]:
    """The frames of the runs, each run decided."""
    assert all(d["decided"] is not None for d in decisions), decisions
    return [name for d in decisions for name in d["frames"]]


def test_frames_after_a_decided_run_are_tracked_from_it(walk, decided_at_truth):
    from cwloc.clip.read import open_clip
    from cwloc.clip.run import localize_clip
    from cwloc.localizer import Localizer
    from cwloc.params import ClipParams, LocalizeParams
    from cwloc.results import LocalizationResult

    scene, folders, camera, truth = walk
    loc = Localizer.open(scene.root)
    cold = loc.localize
    spent = {}  # frame index: CPU seconds of its cold localization

    def cold_fails_after_the_facade(photo, params, intrinsics=None, **kw):
        index = int(Path(photo.path).stem[-4:])
        if index >= FACADE_ONLY:  # localized cold, its pose lost (e.g. blurred by a fast move)
            cpu = time.process_time()
            cold(photo, params, intrinsics, **kw)
            spent[index] = time.process_time() - cpu
            return LocalizationResult(Path(photo.path).name, "not_localized", reason="no pose")
        return cold(photo, params, intrinsics, **kw)

    loc.localize = cold_fails_after_the_facade
    res = localize_clip(
        loc, open_clip(folders[FACADE_ONLY], ClipParams(fps=FPS)), LocalizeParams(), camera
    )
    assert _decided(res.place_decisions) == [f"frame_{i:06d}" for i in range(FACADE_ONLY)]
    after = res.frames[FACADE_ONLY:]
    assert all(f.status == "localized" and f.tracked for f in after), [
        (f.frame.name, f.status, f.raw.reason) for f in after
    ]
    assert all(f.raw.reason == "tracked from the previous frame" for f in after)
    for f in after:  # a frame's cost counts its cold attempt too, and names it apart
        t = f.raw.timings
        assert t["earlier_cpu"] >= spent[f.frame.index] > 0, (f.frame.name, t)
        assert t["cpu"] >= t["earlier_cpu"] and t["total"] >= t["earlier"] + t["tracking"], t
    assert all(f.raw.localized for f in res.frames[:FACADE_ONLY])  # at the decided place
    for f in after:  # (the facade's frames, posed on it alone, are less precise: not asserted)
        dc, dr = pose_errors(f.raw.cam_from_world, truth[f.frame.index])
        assert dc < MAX_CENTER_ERROR and dr < MAX_ANGLE, (f.frame.name, dc, dr)


def test_a_resumed_clip_rebuilds_its_place_decisions(walk, decided_at_truth, tmp_path):
    """The clip (every frame the facade alone) run through, then resumed from its stream
    (every frame done, none localized again): the same place decisions, statuses and poses;
    before, the decided frames came back from the stream localized and ``place_decisions``
    was empty."""
    from cwloc.cli import main

    scene, folders, camera, _ = walk
    table = tmp_path / "camera.txt"
    table.write_text(camera.to_hloc("clip") + "\n")
    out = tmp_path / "clip.json"
    args = ["clip", str(scene.root), str(folders[5]), "--fps", str(FPS), "--intrinsics", str(table),
            "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    once = json.loads(out.read_text())
    assert _decided(once["place_decisions"])  # a run decided, its frames localized there
    assert main([*args, "--resume"]) == 0
    resumed = json.loads(out.read_text())
    assert _summary(resumed["place_decisions"]) == _summary(once["place_decisions"])
    assert [d["log10_p"] for d in resumed["place_decisions"]] == pytest.approx(
        [d["log10_p"] for d in once["place_decisions"]], abs=1e-6
    )
    for a, b in zip(once["frames"], resumed["frames"], strict=True):
        assert (a["name"], a["status"], a["source"]) == (b["name"], b["status"], b["source"])
        assert np.allclose(a["center"], b["center"], atol=1e-6), a["name"]
    lines = out.with_suffix(".jsonl").read_text().splitlines()
    assert len(lines) == 1 + len(once["frames"])  # the header, each frame's first result once
