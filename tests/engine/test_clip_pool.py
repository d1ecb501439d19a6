"""Issue 16, the clip-level place decision (``cwloc.clip.pool``) on the three-places scene's
walk (test_clip's five frames past a facade reused at three places, one of them a facade
alone in the model), each place's hypothesis started at the true pose moved to it
(``twin_pose``) and tracked:

- constructed frames (the first frame's sightings, each finding the repeated structure and
  KEEP of the true place's unique points, a different few each): no frame alone decides,
  together they decide the true place at the pooled test's own level;
- the same sighting four times is not four frames' evidence (each point is counted once);
- frames showing the facade alone (only the features inside it kept): no place decided,
  neither by one frame nor pooled, nor with one place as the run's only hypothesis."""

import json
from pathlib import Path

import numpy as np
import pytest

from cwloc.model.camera import parse_intrinsics_line, projection_center
from cwloc.photo.read import Features

REPO = Path(__file__).resolve().parents[2]
FPS = 12.0
KEEP = 3  # unique points a constructed frame finds (too few alone at the level α / H)


@pytest.fixture(scope="module")
def walk():
    """(index, each frame's features, the hypotheses' start poses, the true one's index,
    the camera, the frames' true poses, the aimed facade's corners)."""
    from cwloc.clip.read import open_clip
    from cwloc.clip.run import _track_features
    from cwloc.localizer import Localizer
    from cwloc.params import ClipParams, LocalizeParams
    from cwloc.photo.read import Photo
    from cwloc_scenes.clips import ClipSpec, clip_path, clip_scene
    from cwloc_scenes.street import THREE_PLACES, build_street, three_places_scene, twin_pose

    scene = three_places_scene(REPO / ".cache" / "scenes")
    spec = ClipSpec(THREE_PLACES, "walk", frames=5, width=400, height=300, focal=350.0)
    clip = clip_scene(spec, REPO / ".cache" / "clips")
    loc = Localizer.open(scene.root)
    camera = parse_intrinsics_line(clip.intrinsics_line())[1]
    p, cp = LocalizeParams(), ClipParams(fps=FPS)
    src = open_clip(clip.pattern, cp)
    feats = [_track_features(loc, Photo(Path(f.name), src.width, src.height, g), p, cp)[0]
             for f, g in src.frames()]  # fmt: skip
    street = build_street(THREE_PLACES)
    poses, aimed = clip_path(street, spec)
    surfaces = street.world.surfaces
    places = street.places[int(street.design[aimed])]
    starts = []
    for b in places:
        q = poses[0] if b == aimed else twin_pose(poses[0], surfaces[aimed], surfaces[b])
        starts.append(np.hstack([q.R, q.t[:, None]]))
    return (loc.index, feats, starts, places.index(aimed), camera, clip.poses(),
            surfaces[aimed].corners())  # fmt: skip


def _track(index, feats, starts, camera):
    from cwloc.clip import pool
    from cwloc.params import ClipParams, LocalizeParams

    times = [k / FPS for k in range(len(feats))]
    p, cp = LocalizeParams(), ClipParams(fps=FPS)
    cameras, candidates = [camera] * len(starts), [[] for _ in feats]
    tracks = pool.track_hypotheses(index, feats, times, starts, cameras, candidates, p, cp)
    assert all(len(t) == len(feats) for t in tracks), "every hypothesis tracked"
    return tracks


def _decide(index, tracks, frames):
    from cwloc.clip import pool
    from cwloc.params import LocalizeParams

    return pool.decide([[t[f] for f in frames] for t in tracks], index, frames, 1,
                       LocalizeParams())  # fmt: skip


def _subset(feats: Features, keep: np.ndarray) -> Features:
    return Features(feats.xy[keep], feats.descriptors[keep])


def _spread(index, s, group: np.ndarray, g: int):
    """Sighting ``s`` as a frame that finds only the unique points of ``group == g`` (each
    of them nearest this frame's centre) and the repeated structure."""
    from dataclasses import replace

    unique = ~index.point_repeated[s.pred.points]
    mine = unique & (group == g)
    found = s.found.found & (~unique | mine)
    matches = replace(s.found, found=found, feature=np.where(found, s.found.feature, -1))
    return replace(s, found=matches, offset=np.where(mine, 0.0, s.offset + 1e3))


def test_frames_ambiguous_alone_are_decided_together(walk):
    index, feats, starts, true, camera, truth, _ = walk
    tracks = _track(index, feats[:1], starts, camera)
    s = tracks[true][0]
    unique_found = np.flatnonzero(s.found.found & ~index.point_repeated[s.pred.points])
    frames = -(-len(unique_found) // KEEP)
    assert frames >= 3, len(unique_found)  # the construction needs a few frames' worth
    group = np.full(len(s.pred.points), -1)
    group[unique_found] = np.arange(len(unique_found)) % frames
    # a clip whose frame g finds the repeated structure and KEEP unique points, its own
    clip = [[_spread(index, s, group, g) if h == true else t[0] for g in range(frames)]
            for h, t in enumerate(tracks)]  # fmt: skip
    for f in range(frames):
        alone = _decide(index, clip, [f])
        assert alone.decided is None, (f, alone.evidence[true].unique, alone.level)
    together = _decide(index, clip, list(range(frames)))
    assert together.decided == true and together.log10_p <= together.level
    doc = json.loads(json.dumps(together.to_json([f"frame_{k:06d}" for k in range(frames)])))
    assert doc["decided"] == true and doc["p_value"] <= 10 ** doc["log10_level"]
    assert together.evidence[true].unique.support >= KEEP * (frames - 1)
    assert [v for h, v in enumerate(together.verdicts) if h != true] == ["ruled out"] * 2
    assert np.linalg.norm(projection_center(s.cam_from_world) - projection_center(truth[0])) < 0.25


def test_the_same_frame_again_is_not_more_evidence(walk):
    """The same sighting four times (not the frame tracked four times: frame k's tracking
    starts from frame k − 1's fitted pose, so its sighting is a slightly different one)."""
    index, feats, starts, true, camera, _, _ = walk
    tracks = _track(index, feats[:1], starts, camera)
    again = [t * 4 for t in tracks]
    once = _decide(index, tracks, [0]).evidence[true].unique
    pooled = _decide(index, again, [0, 1, 2, 3]).evidence[true].unique
    assert once.support > 0  # the true place finds unique points: there is evidence to repeat
    assert (pooled.predicted, pooled.support) == (once.predicted, once.support)
    assert pooled.log10_p == pytest.approx(once.log10_p)


def _facade_alone(feats, truth, corners, camera) -> list[Features]:
    """Each frame's features inside the aimed facade's bounding box in it."""
    cam = camera.to_pycolmap()
    out = []
    for ft, gt in zip(feats, truth, strict=True):
        quad = np.asarray(cam.img_from_cam(corners @ gt[:, :3].T + gt[:, 3]), np.float64)
        inside = np.flatnonzero(((ft.xy >= quad.min(0)) & (ft.xy <= quad.max(0))).all(1))
        out.append(_subset(ft, inside))
    return out


def test_a_facade_alone_is_not_decided_by_pooling(walk):
    index, feats, starts, true, camera, truth, corners = walk
    facade = _facade_alone(feats, truth, corners, camera)
    tracks = _track(index, facade, starts, camera)
    for f in range(len(facade)):
        assert _decide(index, tracks, [f]).decided is None
    pooled = _decide(index, tracks, list(range(len(facade))))
    assert pooled.decided is None, (pooled.log10_p, pooled.level, pooled.verdicts)
    # nor any one place as the run's only hypothesis (its other places ruled out by the
    # frames' own checks): no twin's claims then, only its own repeated structure's region
    for t in tracks:
        alone = _decide(index, [t], list(range(len(facade))))
        assert alone.decided is None, (alone.evidence[0].unique, alone.level)


@pytest.fixture(scope="module")
def unique_flagged(walk):
    """(the index with every point on a unique surface flagged repeated, the run's start
    poses: the true place's, then the twin's whose model holds its facade alone)."""
    from dataclasses import replace

    from cwloc.params import LocalizeParams
    from cwloc.verify.guided import predict
    from cwloc_scenes.street import THREE_PLACES, build_street
    from cwloc_scenes.synth import World, off_surface_points

    index, _, starts, true, camera, _, _ = walk
    street = build_street(THREE_PLACES)
    surfaces = list(zip(street.world.surfaces, street.unique, street.design, strict=True))
    unique = World([s for s, u, _ in surfaces if u], [], {})
    on_unique = ~off_surface_points(unique, index.model.xyz, 0.25)
    flagged = replace(index, point_repeated=index.point_repeated | on_unique)
    # the twin whose start pose predicts the fewest points off the reused facades
    reused = World([s for s, u, d in surfaces if d >= 0 and not u], [], {})
    xyz = index.model.xyz
    off = [off_surface_points(reused, xyz[predict(index, s, camera, LocalizeParams()).points],
                              0.25).sum() for s in starts]  # fmt: skip
    alone = min((h for h in range(len(starts)) if h != true), key=lambda h: off[h])
    return flagged, [starts[true], starts[alone]]


def test_a_unique_neighbour_flagged_repeated_is_evidence_against_a_twin(walk, unique_flagged):
    """The index flags a unique facade's points repeated when they have look-alikes
    elsewhere (generic window parts): on the benchmark street of seed 1, 99 % of the walk's
    unique neighbour's points, and the whole walk stayed lost. Here every point on the
    scene's unique surfaces is flagged so (the generator's ground truth), and the run is
    between the true place and the twin whose model holds the facade alone (nothing where
    the frame shows the neighbours, as seed 1's twin at the end of its row). The true place
    predicts that structure where the twin predicts none: relative to the run's places it
    is not repeated, it is found beyond chance and decides the run (before, the index's
    flag alone said repeated, and the run stayed ambiguous). Frames of the facade alone
    (the same flags) are still not decided: the neighbours' structure is not in them."""
    _, feats, _, _, camera, truth, corners = walk
    flagged, starts = unique_flagged
    tracks = _track(flagged, feats, starts, camera)
    d = _decide(flagged, tracks, list(range(len(feats))))
    assert d.decided == 0 and d.log10_p <= d.level, (d.log10_p, d.level, d.verdicts)
    assert d.verdicts == ["decided", "ruled out"]
    for s, gt in zip(tracks[0], truth, strict=True):
        assert np.linalg.norm(projection_center(s.cam_from_world) - projection_center(gt)) < 0.25
    facade = _facade_alone(feats, truth, corners, camera)
    alone = _decide(flagged, _track(flagged, facade, starts, camera), list(range(len(facade))))
    assert alone.decided is None, (alone.log10_p, alone.level, alone.verdicts)
