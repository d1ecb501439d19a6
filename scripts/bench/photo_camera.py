"""Photo to camera: end-to-end time per photo (decode + SIFT + matching + RANSAC + place
check, nothing cached), today's single COLMAP-sized SIFT pass against the anytime passes, in
one run, on real photos of two sizes by leave-one-out (models built at the photos' size with
COLMAP's defaults) and on generated scenes; COLMAP's own registration as the peer, SIFT
included on both sides."""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from cwloc.localizer import Localizer
from cwloc.model.camera import pose_errors
from cwloc.params import IndexParams, LocalizeParams

from .data import BENCH_CACHE, DATASETS
from .eval import Outcome, Query, summarize
from .tables import fmt, table

log = logging.getLogger(__name__)

REAL_SETS = ("sacre_coeur", "sceaux_castle")  # ~1 MP Internet photos; 6 MP, one camera
# photos per set in a full run (today's single pass costs ~10-20 s CPU per 6 MP photo)
SUBSET = {"sacre_coeur": 10, "sceaux_castle": 6}
TODAY = (
    "today: one pass (max_image_size 3200, first_octave −1)",
    LocalizeParams(coarse_image_size=0),
)
ANYTIME = ("anytime passes (new defaults)", LocalizeParams())


def images_key(images: Path) -> str:
    """Content key of a photo folder (names and bytes) and the pycolmap version."""
    import pycolmap

    h = hashlib.sha1(pycolmap.__version__.encode())
    for path in sorted(images.iterdir()):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:10]


def real_set(name: str):
    """Leave-one-out photos of a real set, the models cached by content (None: absent)."""
    from .real import leave_one_out

    images = DATASETS / name / "images"
    if not images.is_dir():
        return None
    return leave_one_out(images, BENCH_CACHE / f"{name}-{images_key(images)}")


def end_to_end(loc: Localizer, query: Query, params: LocalizeParams) -> tuple[Outcome, list]:
    """One photo localized as a user does, timed whole (wall and process CPU): its outcome
    (wall and CPU in the match_ransac fields) and its SIFT passes."""
    wall, cpu = time.perf_counter(), time.process_time()
    res = loc.localize(query.path, params, query.intrinsics)  # no hooks: SIFT not memoized
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    center = rotation = float("nan")
    if res.localized and query.gt is not None:
        center, rotation = pose_errors(res.cam_from_world, query.gt)
        center *= query.unit
    out = Outcome(
        query=query.name, negative=query.negative, localized=res.localized,
        inliers=res.num_inliers if res.localized else 0, matches=0, center_error=center,
        rotation_error=rotation, sift_seconds=res.timings.get("features", float("nan")),
        match_ransac_seconds=wall, match_ransac_cpu=cpu, counts=dict(res.counts),
        stages={"verification_cpu": res.timings.get("verification_cpu", float("nan"))},
        ranked_images=[], relevant=query.relevant, reason=res.reason,
    )  # fmt: skip
    return out, res.passes


def _p(values: list[float], q: float) -> float:
    vals = [v for v in values if np.isfinite(v)]
    return float(np.percentile(vals, q)) if vals else float("nan")


def _row(where: str, label: str, runs: list[tuple[Outcome, list]], unit: str) -> list:
    outs = [o for o, _ in runs]
    row = summarize(label, outs)
    pos = [(o, p) for o, p in runs if not o.negative]
    wall = [o.match_ransac_seconds for o, _ in pos]
    cpu = [o.match_ransac_cpu for o, _ in pos]
    coarse = sum(len(p) == 1 and o.localized for o, p in pos)
    size = _p([float(p[-1]["image_size"]) for _, p in pos if p], 50)
    check = [1000 * o.stages.get("verification_cpu", float("nan")) for o in outs]
    return [
        where, label, f"{row.localized}/{row.queries}",
        " / ".join(fmt(v) for v in row.recall.values()),
        f"{fmt(row.error_median)} {unit}", fmt(row.rotation_median),
        fmt(_p(wall, 50)), fmt(_p(wall, 90)), fmt(_p(cpu, 50)), fmt(_p(cpu, 90)),
        fmt(row.sift_median), f"{coarse}/{len(pos)}", fmt(size), fmt(_p(check, 50)),
        f"{row.false_positives}/{row.negatives}" if row.negatives else "—",
    ]  # fmt: skip


HEADERS = [
    "photos", "defaults", "localized", "recall (3 thresholds)", "median centre error",
    "median rotation error °", "wall s median", "wall s p90", "CPU s median", "CPU s p90",
    "SIFT s median", "accepted at the first pass", "image size of the result (median px)",
    "place check CPU ms median (photos and negatives)",
    "negatives localized",
]  # fmt: skip


def _compare(jobs: list[tuple[Localizer, Query]]) -> dict[str, list[tuple[Outcome, list]]]:
    """Today's and the new defaults on each photo, one after the other (same load)."""
    runs: dict[str, list] = {TODAY[0]: [], ANYTIME[0]: []}
    for loc, q in jobs:
        for label, params in (TODAY, ANYTIME):
            runs[label].append(end_to_end(loc, q, params))
    return runs


def _peer_ratio(b, label: str, count: int) -> tuple[list[list], dict]:
    """COLMAP's registration (SIFT included, one thread) against cw end to end, CPU."""
    from .colmap import register

    scene, loc = b.scene(label), b.localizer(label)
    queries = [q for q in b.queries(label) if not q.negative][:count]
    rows, data = [], []
    for q in queries:
        cpu = time.process_time()
        peer = register(q, scene.sparse, scene.database)
        peer_cpu = time.process_time() - cpu
        today, _ = end_to_end(loc, q, TODAY[1])
        new, _ = end_to_end(loc, q, ANYTIME[1])
        rows.append([q.name, fmt(peer.registered), fmt(peer_cpu), fmt(today.match_ransac_cpu),
                     fmt(new.match_ransac_cpu), fmt(peer_cpu / today.match_ransac_cpu),
                     fmt(peer_cpu / new.match_ransac_cpu)])  # fmt: skip
        data.append({"query": q.name, "colmap_cpu": peer_cpu, "today_cpu": today.match_ransac_cpu,
                     "new_cpu": new.match_ransac_cpu, "registered": peer.registered})  # fmt: skip
    return rows, data


def index_build_comparison(root: Path, clusters: int) -> dict:
    """v_NN searched in kd-trees (64 checks, the index's until issue 13) against the default
    k-means tree on the same model, in one process: CPU per stage, the place-check flags bit
    for bit, v_NN against exact."""
    from cwloc.cw.index import build_index, csr, exact_nearest
    from cwloc.model.reader import load_model, resolve_paths

    model = load_model(resolve_paths(root))
    out = {"views": int(model.num_views), "clusters": clusters}
    builds = {}
    for name, params in (("former", IndexParams(clusters=clusters, vnn_branching=0,
                                                vnn_checks=64)),
                         ("new", IndexParams(clusters=clusters))):  # fmt: skip
        stages: dict[str, float] = {}
        last = [time.process_time(), ""]

        def progress(stage: str, _f: float, stages=stages, last=last) -> None:
            name = stage.split(":")[0]
            if name != last[1]:
                now = time.process_time()
                stages[last[1]] = stages.get(last[1], 0.0) + now - last[0]
                last[:] = [now, name]

        cpu = time.process_time()
        builds[name] = build_index(model, params, progress=progress)
        stages[last[1]] = stages.get(last[1], 0.0) + time.process_time() - last[0]
        stages.pop("", None)
        out[name] = {"cpu": time.process_time() - cpu, "stages": stages}
    former, new = builds["former"], builds["new"]
    out["flags_equal"] = bool(np.array_equal(former.point_repeated, new.point_repeated))
    out["flags"] = int(new.point_repeated.sum())
    members, starts = csr(new.view_cluster, np.arange(model.num_views), new.num_clusters)
    rng = np.random.default_rng(0)
    rel = {"former": [], "new": []}
    for c in range(new.num_clusters):
        ids = members[starts[c] : starts[c + 1]]
        if len(ids) <= 4096:
            continue
        sample = rng.choice(ids, min(500, len(ids)), replace=False)
        d, pt = new.descriptors, model.view_point
        exact, _ = exact_nearest(d[sample], d[ids], pt[ids], pt[sample])
        for name, index in builds.items():
            rel[name] += list(index.view_nn_dist[sample] / exact - 1)
    for name, r in rel.items():
        if r:
            out[name]["vnn_over_exact_median"] = float(np.median(r))
            out[name]["vnn_over_exact_p90"] = float(np.percentile(r, 90))
            out[name]["vnn_exact_share"] = float(np.mean(np.array(r) < 1e-6))
    return out


def _over_exact(build: dict) -> str:
    return f"{fmt(build.get('vnn_over_exact_median'))} / {fmt(build.get('vnn_over_exact_p90'))}"


def build_table(build: dict, label: str) -> str:
    """The index build comparison as markdown."""
    md = ""
    md += "\n\nIndex build, v_NN searched in kd-trees (64 checks) against the default k-means "
    md += f"tree ({IndexParams().vnn_checks} checks), both once per 3D point, generated {label} "
    md += f"in {build['clusters']} clusters ({build['views']:,} views), CPU measured on it:\n\n"
    md += table(
        ["build", "CPU s", "CPU s per 1M views", "stages (CPU s)",
         "v_NN over exact: median / p90", "v_NN exact"],
        [[shown, fmt(build[n]["cpu"]), fmt(build[n]["cpu"] / build["views"] * 1e6),
          ", ".join(f"{k} {v:.2f}" for k, v in build[n]["stages"].items()),
          _over_exact(build[n]),
          fmt(build[n].get("vnn_exact_share"))]
         for n, shown in (("former", "kd-trees"), ("new", "k-means tree (default)"))],
    )  # fmt: skip
    md += f"\n\nPlace-check flags bit for bit equal: {fmt(build['flags_equal'])} "
    md += f"({build['flags']:,} repeated points)."
    return md


def section_photo_camera(b) -> None:
    from .data import FIXTURE, scene_ready, size_series

    xl = [s.spec for s in size_series() if s.label == "XL"]
    on = "XL" if not b.cfg.quick and xl and scene_ready(xl[0]) else "T"  # the 1M-view scene
    build = index_build_comparison(b.scene(on).root, 50 if on == "XL" else 5)
    log.info("index build: %s", build)
    peer_rows, peer = _peer_ratio(b, "T", 3 if b.cfg.quick else 6)
    index_cache = BENCH_CACHE / "index"
    rows, data = [], {"index_build": build, "peer": peer}
    notes = []
    for name in REAL_SETS:
        loos = real_set(name)
        if loos is None:
            notes.append(f"{name}: absent, skipped")
            continue
        loos = loos[: 3 if b.cfg.quick else SUBSET[name]]
        jobs = [(Localizer.open(x.workspace, cache_dir=index_cache),
                 replace(x.query, unit=100 * x.query.unit)) for x in loos]  # fmt: skip
        w, h = jobs[0][0].model.image_cameras[0].width, jobs[0][0].model.image_cameras[0].height
        runs = _compare(jobs)
        where = f"{name} leave-one-out ({len(jobs)} photos, model images {w}×{h})"
        rows += [_row(where, label, r, "% of extent") for label, r in runs.items()]
        data[name] = runs
        del jobs
    generated = [("T", FIXTURE)] + [(s.label, s.spec) for s in size_series() if s.label == "XL"]
    for label, spec in generated:
        if label != "T" and not scene_ready(spec):
            notes.append(f"scene {label} ({spec.name}): not generated, skipped")
            continue
        loc = b.localizer(label)
        queries = b.queries(label)
        runs = _compare([(loc, q) for q in queries])
        where = f"generated {label} ({loc.model.num_views:,} views, {len(queries)} photos)"
        rows += [_row(where, lbl, r, "m") for lbl, r in runs.items()]
        data[label] = runs
    md = table(HEADERS, rows)
    md += ("\n\nRecall thresholds: (0.25, 2°), (0.5, 5°), (5, 10°) in metres on generated scenes, "
           "in % of the scene extent on real photos. End to end: `Localizer.localize` on the "
           "photo file (decode, SIFT, matching, RANSAC, place check), nothing cached.")  # fmt: skip
    if notes:
        md += "\n\n" + "; ".join(notes) + "."
    md += "\n\nCOLMAP registration against cw, SIFT included on both sides (CPU s):\n\n"
    md += table(["query", "COLMAP registered", "COLMAP CPU s", "cw today CPU s",
                 "cw new CPU s", "× today", "× new"], peer_rows)  # fmt: skip
    md += build_table(build, on)
    b.report.add("Photo to camera (end to end per photo, today's defaults vs anytime passes)",
                 md, "photo_camera", data)  # fmt: skip


if __name__ == "__main__":  # build the leave-one-out models: python -m bench.photo_camera
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    for name in REAL_SETS:
        t = time.process_time()
        loos = real_set(name)
        log.info("%s: %s photos, %.0f s CPU", name, None if loos is None else len(loos),
                 time.process_time() - t)  # fmt: skip
