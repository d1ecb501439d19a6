"""Benchmark section ``clip`` (issue 16): generated clips through the realistic streets
(``cwloc_scenes.clips``: a walk past a reused facade, a pan, a fast turn) localized frame by
frame (``cwloc.clip``), against their exact ground truth; every 4th frame also localized
cold alone, for the cost and the accuracy of frames without tracking."""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field, replace

import numpy as np

from cwloc.clip.read import open_clip
from cwloc.clip.run import ClipResult, localize_clip
from cwloc.clip.smooth import angle_deg
from cwloc.localizer import Localizer
from cwloc.model.camera import parse_intrinsics_line, pose_errors, projection_center
from cwloc.params import ClipParams, LocalizeParams
from cwloc.photo.read import Photo
from cwloc_scenes.clips import ClipSpec, GeneratedClip, clip_scene
from cwloc_scenes.street import THREE_PLACES, street_scene

from .data import BENCH_CACHE, SCENES
from .photo_camera import DATASETS
from .realistic import BENCH_STREET, INDEX_CACHE
from .tables import fmt, table

log = logging.getLogger(__name__)

SEEDS = (0, 1, 2)  # the constants of cwloc.clip were chosen on these
HELD_OUT_SEEDS = (3,)
FRAMES = {"walk": 72, "pan": 36, "turn": 36}
GOOD_M, GOOD_DEG = 0.25, 2.0  # the per-frame target
TWIN_M = 2.0  # a frame farther off than this and nearer another place of its design: a twin
COLD_EVERY = 4  # every this many frames is also localized cold alone
STILL = 1e-6  # m/s²: the true jitter of a camera that stands (the pan): no ratio to it


@dataclass
class ClipRow:
    seed: int
    kind: str
    frames: int
    localized: int = 0
    interpolated: int = 0
    lost: int = 0
    tracked: int = 0
    tracked_after_cold: int = 0  # of those, tracked after a cold attempt (``_continue``)
    within: float = 0.0  # share of all frames with a final pose within (GOOD_M, GOOD_DEG)
    twins_raw: int = 0
    twins_final: int = 0
    centre_raw: list = field(default_factory=list)  # per localized frame, m
    centre_final: list = field(default_factory=list)
    angle_raw: list = field(default_factory=list)  # degrees
    angle_final: list = field(default_factory=list)
    jitter_raw: float = float("nan")  # RMS of the centre's second difference, m/s²
    jitter_final: float = float("nan")
    jitter_truth: float = float("nan")
    reprojection_before: float = float("nan")  # median px
    reprojection_after: float = float("nan")
    tracked_cpu: list = field(default_factory=list)  # s per tracked frame (with its cold attempt)
    tracked_wall: list = field(default_factory=list)
    cold_cpu: list = field(default_factory=list)  # s per frame localized cold alone
    cold_wall: list = field(default_factory=list)
    cold_localized: float = 0.0  # share of those frames localized cold alone
    cold_within: float = 0.0
    wall_s: float = 0.0
    cpu_s: float = 0.0


def _twin(pose: np.ndarray, truth: dict) -> bool:
    """Farther than TWIN_M from the true centre and nearest another place of the design."""
    centre = projection_center(pose)
    places = np.array(truth["places"])
    if len(places) < 2:
        return False
    d = np.linalg.norm(places - centre, axis=1)
    return bool(d[truth["true_place"]] > TWIN_M and int(d.argmin()) != truth["true_place"])


def _jitter(centres: np.ndarray, ok: np.ndarray, dt: float) -> float:
    """RMS over runs of three consecutive posed frames of |c₋ − 2c + c₊| / dt²."""
    trip = ok[:-2] & ok[1:-1] & ok[2:]
    if not trip.any():
        return float("nan")
    acc = (centres[:-2] - 2 * centres[1:-1] + centres[2:])[trip] / dt**2
    return float(np.sqrt((np.linalg.norm(acc, axis=1) ** 2).mean()))


def measure(loc: Localizer, clip: GeneratedClip, seed: int) -> ClipRow:
    params = LocalizeParams()
    camera = parse_intrinsics_line(clip.intrinsics_line())[1]
    source = open_clip(clip.pattern, ClipParams(fps=clip.spec.fps))
    t, cpu = time.perf_counter(), time.process_time()
    res: ClipResult = localize_clip(loc, source, params, camera)
    row = ClipRow(seed, clip.spec.kind, len(res.frames), wall_s=time.perf_counter() - t,
                  cpu_s=time.process_time() - cpu)  # fmt: skip
    counts = res.counts()
    row.localized, row.interpolated, row.lost = (
        counts[k] for k in ("localized", "interpolated", "lost")
    )
    row.tracked = counts["tracked"]
    truth = clip.poses()
    dt = 1 / clip.spec.fps
    good = 0
    for f, gt, tr in zip(res.frames, truth, clip.truth, strict=True):
        if f.cam_from_world is not None:
            dc, dr = pose_errors(f.cam_from_world, gt)
            good += dc <= GOOD_M and dr <= GOOD_DEG
            row.twins_final += _twin(f.cam_from_world, tr)
        if f.raw.localized:
            row.twins_raw += _twin(f.raw.cam_from_world, tr)
            if f.status == "localized":
                dc, dr = pose_errors(f.raw.cam_from_world, gt)
                row.centre_raw.append(dc)
                row.angle_raw.append(dr)
                dc, dr = pose_errors(f.cam_from_world, gt)
                row.centre_final.append(dc)
                row.angle_final.append(dr)
        if f.tracked and f.raw.localized:  # the frame's whole cost, a cold attempt's too
            row.tracked_cpu.append(f.raw.timings["cpu"])
            row.tracked_wall.append(f.raw.timings["total"])
            row.tracked_after_cold += "earlier" in f.raw.timings
    row.within = good / len(res.frames)
    raw_ok = np.array([f.raw.localized for f in res.frames])
    fin_ok = np.array([f.cam_from_world is not None for f in res.frames])
    raw_c = np.array([projection_center(f.raw.cam_from_world) if ok else np.zeros(3)
                      for f, ok in zip(res.frames, raw_ok, strict=True)])  # fmt: skip
    fin_c = np.array([projection_center(f.cam_from_world) if ok else np.zeros(3)
                      for f, ok in zip(res.frames, fin_ok, strict=True)])  # fmt: skip
    row.jitter_raw, row.jitter_final = _jitter(raw_c, raw_ok, dt), _jitter(fin_c, fin_ok, dt)
    row.jitter_truth = _jitter(np.array([projection_center(g) for g in truth]), fin_ok, dt)
    before = [f.reprojection_before for f in res.frames if np.isfinite(f.reprojection_before)]
    after = [f.reprojection_after for f in res.frames if np.isfinite(f.reprojection_after)]
    row.reprojection_before = float(np.median(before)) if before else float("nan")
    row.reprojection_after = float(np.median(after)) if after else float("nan")
    cold_good = cold_ok = 0
    for frame, gray in source.frames(skip=set(source.indices) - set(source.indices[::COLD_EVERY])):
        if gray is None:
            continue
        photo = Photo(frame.file, source.width, source.height, gray)
        t, cpu = time.perf_counter(), time.process_time()
        r = loc.localize(photo, params, camera)
        row.cold_cpu.append(time.process_time() - cpu)
        row.cold_wall.append(time.perf_counter() - t)
        if r.localized:
            cold_ok += 1
            dc, dr = pose_errors(r.cam_from_world, truth[frame.index])
            cold_good += dc <= GOOD_M and dr <= GOOD_DEG
    row.cold_localized = cold_ok / max(len(row.cold_cpu), 1)
    row.cold_within = cold_good / max(len(row.cold_cpu), 1)
    log.info("clip %s seed %d: %s", clip.spec.kind, seed, counts)
    return row


def _med(v) -> float:
    return float(np.median(v)) if len(v) else float("nan")


def _p95(v) -> float:
    return float(np.percentile(v, 95)) if len(v) else float("nan")


def clip_table(rows: list[ClipRow]) -> str:
    head = ["seed", "clip", "frames", "localized / interp. / lost",
            "tracked (after a cold attempt)",
            f"within {GOOD_M:g} m, {GOOD_DEG:g}°", "at a twin (raw / final)",
            "centre m median / p95 raw", "smoothed", "rotation ° median / p95 raw", "smoothed",
            "jitter m/s² raw / smoothed / truth", "reproj. px before / after",
            "CPU s / frame tracked / cold", "wall s tracked / cold",
            "cold alone: localized, within"]  # fmt: skip
    out = []
    for r in rows:
        out.append([
            str(r.seed), r.kind, str(r.frames), f"{r.localized} / {r.interpolated} / {r.lost}",
            f"{r.tracked} ({r.tracked_after_cold})", f"{100 * r.within:.0f} %",
            f"{r.twins_raw} / {r.twins_final}",
            f"{fmt(_med(r.centre_raw))} / {fmt(_p95(r.centre_raw))}",
            f"{fmt(_med(r.centre_final))} / {fmt(_p95(r.centre_final))}",
            f"{fmt(_med(r.angle_raw))} / {fmt(_p95(r.angle_raw))}",
            f"{fmt(_med(r.angle_final))} / {fmt(_p95(r.angle_final))}",
            f"{fmt(r.jitter_raw)} / {fmt(r.jitter_final)} / {fmt(r.jitter_truth)}",
            f"{fmt(r.reprojection_before)} / {fmt(r.reprojection_after)}",
            f"{fmt(_med(r.tracked_cpu))} / {fmt(_med(r.cold_cpu))}",
            f"{fmt(_med(r.tracked_wall))} / {fmt(_med(r.cold_wall))}",
            f"{100 * r.cold_localized:.0f} %, {100 * r.cold_within:.0f} %",
        ])  # fmt: skip
    return table(head, out)


def targets(rows: list[ClipRow]) -> list[tuple[str, str, bool]]:
    frames = sum(r.frames for r in rows)
    within = sum(r.within * r.frames for r in rows) / frames
    twins = sum(r.twins_final for r in rows)
    tracked = np.concatenate([r.tracked_cpu for r in rows]) if rows else np.zeros(0)
    cold = np.concatenate([r.cold_cpu for r in rows]) if rows else np.zeros(0)
    ratio = _med(cold) / _med(tracked)
    moving = [r for r in rows if np.isfinite(r.jitter_final) and r.jitter_truth > STILL]
    jit = [r.jitter_final / r.jitter_truth for r in moving]
    return [
        (f"≥ 98 % of frames within ({GOOD_M:g} m, {GOOD_DEG:g}°)",
         f"{100 * within:.1f} % of {frames}", within >= 0.98),
        ("no frame at a wrong twin", f"{twins} (smoothed poses)", twins == 0),
        ("tracked frames ≥ 5× cheaper than cold (median CPU)",
         f"{ratio:.1f}× ({_med(tracked):.3f} vs {_med(cold):.3f} CPU s)", ratio >= 5),
        ("jitter within 2× the ground truth's (clips whose camera moves)",
         f"max {max(jit):.2f}×, median {_med(jit):.2f}× over {len(jit)} clips" if jit else "—",
         bool(jit) and max(jit) <= 2),
    ]  # fmt: skip


def section_clip_heldout(b) -> None:
    """Benchmark section ``clip_heldout``: the same on a seed no constant was chosen on (not
    with --quick)."""
    if not b.cfg.quick:
        section_clip(b, HELD_OUT_SEEDS, "clip_heldout")


def section_clip(b, seeds: tuple[int, ...] = SEEDS, key: str = "clip") -> None:
    """Benchmark section ``clip`` (issue 16)."""
    specs = [THREE_PLACES] if b.cfg.quick else [replace(BENCH_STREET, seed=s) for s in seeds]
    rows: list[ClipRow] = []
    for spec in specs:
        scene = street_scene(spec, SCENES)
        loc = Localizer.open(scene.root, cache_dir=INDEX_CACHE)
        for kind, frames in FRAMES.items():
            clip = clip_scene(ClipSpec(spec, kind, frames=frames), BENCH_CACHE / "clips")
            rows.append(measure(loc, clip, spec.seed))
        goals = targets(rows)
        md = [
            f"Clips of `cwloc_scenes.clips` through the streets of `cwloc_scenes.street` "
            f"({specs[0].name}, seeds {', '.join(str(s.seed) for s in specs)}): 640×480 at "
            f"12 fps, the clip's camera given; method cw with its place check, the clip "
            f"defaults (`ClipParams`). *raw*: each frame's own pose (localized frames); "
            f"*smoothed*: the robust smoother's; *cold alone*: every {COLD_EVERY}th frame "
            "localized without tracking (its CPU and wall time are the cold column); a "
            "tracked frame's time counts its cold attempt when it had one (tracked after a "
            "cold attempt: a frame `_continue` tracked from a localized neighbour). Jitter: "
            "RMS of the camera centre's second difference over consecutive frames, m/s² (the "
            "pan's camera stands still: its true jitter is 0, no ratio is taken). "
            "The machine was shared (2 cores, other jobs running).",
            "",
            table(
                ["target (issue 16)", "measured", "met"],
                [[t, m, "yes" if ok else "**no**"] for t, m, ok in goals],
            ),  # fmt: skip
            "",
            clip_table(rows),
        ]
        title = "Clips: footage into one animated camera (issue 16)"
        if key != "clip":
            title += ", held-out seeds"
        b.report.add(title, "\n".join(md), key, {"rows": rows, "targets": goals})


# ----------------------------------------------------------------------------- real footage

FOX = DATASETS / "fox" / "images"
FOX_SIZE = 1600  # SIFT max image size of the models and the frames (the README's measurement)


def _sim3(src: np.ndarray, dst: np.ndarray):
    """(scale, R, t) with dst ≈ s R src + t (pycolmap's estimate_sim3d)."""
    import pycolmap

    sim = pycolmap.estimate_sim3d(np.asarray(src, np.float64), np.asarray(dst, np.float64))
    return float(sim.scale), np.asarray(sim.rotation.matrix()), np.asarray(sim.translation)


def section_clip_fox(b) -> None:
    """Benchmark section ``clip_fox`` (issue 16): the fox frames (a handheld phone capture
    subsampled to 50 frames, in order): a model of every other frame, the others tracked as
    a clip (focal estimated jointly), compared with a COLMAP reconstruction of all 50
    aligned by a similarity on the shared frames' centres (no metric scale)."""
    import pycolmap

    from cwloc_scenes.holdout import build_model, scene_extent

    title = "Real footage: the fox frames as a clip (issue 16)"
    if not FOX.is_dir():
        b.report.add(title, f"skipped: {FOX} not present", "clip_fox", None)
        return
    names = sorted(p.name for p in FOX.iterdir() if p.suffix.lower() == ".jpg")
    model_names, clip_names = names[::2], names[1::2]
    t, cpu = time.perf_counter(), time.process_time()
    part = build_model(FOX, BENCH_CACHE / "fox" / "every_other", FOX_SIZE, model_names)
    full = build_model(FOX, BENCH_CACHE / "fox" / "all", FOX_SIZE, names)
    build_wall, build_cpu = time.perf_counter() - t, time.process_time() - cpu
    rec_part = pycolmap.Reconstruction(str(part / "sparse" / "0"))
    rec_full = pycolmap.Reconstruction(str(full / "sparse" / "0"))

    def poses(rec) -> dict[str, np.ndarray]:
        return {im.name: im.cam_from_world().matrix() for im in rec.images.values()
                if im.has_pose}  # fmt: skip

    p_part, p_full = poses(rec_part), poses(rec_full)
    shared = [n for n in model_names if n in p_part and n in p_full]
    scale, rot, shift = _sim3(
        [projection_center(p_part[n]) for n in shared],
        [projection_center(p_full[n]) for n in shared],
    )
    extent = scene_extent(np.array([p.xyz for p in rec_full.points3D.values()]))
    frames_dir = BENCH_CACHE / "fox" / "clip_frames"  # links to the dataset's files, in order
    shutil.rmtree(frames_dir, ignore_errors=True)
    frames_dir.mkdir(parents=True)
    for i, name in enumerate(clip_names):
        (frames_dir / f"frame_{i:04d}.jpg").symlink_to(FOX / name)
    centres = np.array([projection_center(p) for p in p_part.values()])
    spread = float(np.linalg.norm(centres.max(0) - centres.min(0)))
    # no metric scale and gaps between frames: a frame may move up to the model's camera spread
    cp = ClipParams(fps=1.0, max_speed=spread, max_turn=180.0)
    params = LocalizeParams(max_image_size=FOX_SIZE)
    loc = Localizer.open(part, cache_dir=INDEX_CACHE)
    t, cpu = time.perf_counter(), time.process_time()
    res = localize_clip(loc, open_clip(frames_dir, cp), params)
    wall, cpu = time.perf_counter() - t, time.process_time() - cpu

    def errors(pose, gt) -> tuple[float, float]:
        """(centre error / extent, rotation °) of a pose of the every-other model, mapped
        into the full reconstruction by the similarity."""
        centre = scale * rot @ projection_center(pose) + shift
        err_c = float(np.linalg.norm(centre - projection_center(gt)) / extent)
        return err_c, float(angle_deg(pose[:, :3] @ rot.T, gt[:, :3]))

    rows, errs, raw_errs = [], [], []
    for f, name in zip(res.frames, clip_names, strict=True):
        gt = p_full.get(name)
        final = raw = (float("nan"), float("nan"))
        if gt is not None and f.cam_from_world is not None:
            final = errors(f.cam_from_world, gt)
            errs.append(final)
        if gt is not None and f.raw.localized:
            raw = errors(f.raw.cam_from_world, gt)
            raw_errs.append(raw)
        how = "track" if f.tracked else "cold"
        cost = fmt(f.raw.timings.get("cpu", 0.0))
        rows.append([name, f.status, how, str(f.raw.num_inliers),
                     f"{100 * raw[0]:.2f} % / {100 * final[0]:.2f} %",
                     f"{fmt(raw[1])} / {fmt(final[1])}", cost])  # fmt: skip
    c = res.counts()
    e = np.array(errs) if errs else np.zeros((0, 2))
    er = np.array(raw_errs) if raw_errs else np.zeros((0, 2))
    tracked = [f.raw.timings["cpu"] for f in res.frames if f.tracked and f.raw.localized]
    cold = [f.raw.timings["cpu"] for f in res.frames if not f.tracked]
    md = [
        f"{len(clip_names)} frames ({clip_names[0]} … {clip_names[-1]}, every other of the 50) "
        f"tracked in a model of the other {len(model_names)} ({rec_part.num_reg_images()} "
        f"registered, {rec_part.num_points3D():,} points), compared with the COLMAP "
        f"reconstruction of all 50 ({rec_full.num_reg_images()} registered), aligned by a "
        f"similarity on the {len(shared)} shared frames' centres; centre error relative to "
        f"the scene extent ({extent:.2f} model units). SIFT at {FOX_SIZE} px; focal "
        f"estimated jointly: {res.intrinsics.fx:.1f} px (the source's fl_x: 1375.5 px). "
        f"Models built in {build_wall:.0f} s wall, {build_cpu:.0f} CPU s (cached after).",
        "",
        table(["frames", "localized / interp. / lost", "tracked", "poses",
               "centre error median / max", "rotation ° median / max",
               "CPU s / frame tracked / cold", "clip wall s, CPU s"],
              [[str(len(res.frames)), f"{c['localized']} / {c['interpolated']} / {c['lost']}",
                str(c["tracked"]), label,
                f"{100 * _med(x[:, 0]):.2f} % / {100 * x[:, 0].max():.2f} %" if len(x) else "—",
                f"{fmt(_med(x[:, 1]))} / {fmt(x[:, 1].max())}" if len(x) else "—",
                f"{fmt(_med(tracked))} / {fmt(_med(cold))}", f"{wall:.0f}, {cpu:.0f}"]
               for label, x in (("raw", er), ("smoothed", e))]),
        "",
        table(["frame", "status", "source", "inliers", "centre error raw / smoothed",
               "rotation ° raw / smoothed", "CPU s"], rows),
    ]  # fmt: skip
    b.report.add(title, "\n".join(md), "clip_fox",
                 {"counts": c, "errors": errs, "raw_errors": raw_errs})  # fmt: skip
