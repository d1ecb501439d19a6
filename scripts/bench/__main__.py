"""cwloc benchmark suite (issues #2 and #6): the tables and figures of Díaz & Fowlkes (and of
Li et al. and Cheng et al.), peers side by side, and how cost grows with the model. One thread;
SIFT extraction reported separately.

    scripts/dev bench            # everything (generates/caches scenes)
    scripts/dev bench --quick    # a few minutes, on the tests' scene

Writes results/benchmark.md, results/benchmark.json and PNG figures (results/quick/ with
--quick); --update-readme puts the tables into README.md's "## Benchmark" section.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from cwloc.errors import CwlocError
from cwloc.localizer import Localizer
from cwloc.params import IndexParams, LocalizeParams
from cwloc_scenes.synth import Scene

from .blender import section_blender
from .build import BuildCost, run_child
from .clip import section_clip, section_clip_fox, section_clip_heldout
from .cluster import section_cluster
from .data import (
    BENCH_CACHE,
    FIXTURE,
    REPO,
    SACRE_COEUR,
    get_scene,
    scene_queries,
    scene_ready,
    size_series,
)
from .eval import (
    MethodRow,
    Outcome,
    Query,
    available_methods,
    recognition,
    run_queries,
    summarize,
)
from .figs import Axes, Series, plot
from .li_cheng import section_p2f, section_vfgf
from .photo_camera import section_photo_camera
from .places import section_places
from .presets import section_presets
from .readme import update_readme, update_subsections
from .realistic import section_lookalike, section_realistic, section_realistic_heldout
from .responsiveness import section_responsiveness
from .tables import (
    TargetRow,
    clusters_tables,
    fmt,
    method_table,
    ms,
    recognition_table,
    table,
    targets_table,
)

log = logging.getLogger("benchmark")
INDEX_CACHE = BENCH_CACHE / "index"
ALL_FEATURES = 10**6  # N_F "all": every query feature
CORE = ("cw (P3P)", "global")  # run on every scene of the size series
# the cost-vs-size figures' axes, drawn by a run and again by ``redraw``
STAGES_AXES = Axes(
    "Median per-photo time per stage vs model size (1 thread)", "views", "seconds", True, True
)
INDEX_AXES = Axes(
    "Index build time and memory vs model size (cw and global share the index)",
    "views",
    "seconds / GB",
    True,
    True,
)


@dataclass(frozen=True)
class Config:
    """What one run measures; ``quick`` is a subset of the full run."""

    quick: bool
    sizes: tuple[str, ...]  # size-series labels (FIXTURE = the tests' scene)
    main: str  # the repeated-facade scene of Tables 1–4 (≥ 100k views in the full run)
    method_budget: float  # seconds of matching per (scene, method) before queries are cut
    core_budget: float  # the same for cw (P3P) and global, the cost-vs-size pair
    min_queries: int
    all_methods: tuple[str, ...]  # scenes where every method runs (else cw and global only)
    anytime_queries: int
    clusters_queries: int
    nf_values: tuple[int, ...]
    nb_values: tuple[int, ...]
    extraction_scene: str
    extraction_queries: int
    extraction_size: tuple[int, int]  # render size of the high-resolution queries
    peer: tuple[tuple[str, int], ...]  # (scene, number of queries) for COLMAP registration

    @classmethod
    def full(cls) -> Config:
        return cls(
            False,
            ("S", "M", "L", "XL"),
            "L",
            60.0,
            240.0,
            2,
            ("M", "L"),
            10,
            6,
            (50, 100, 200, 300, 500),
            (50, 100, 200, 300, 500),
            "M",
            4,
            (3200, 2400),
            (("M", 5), ("L", 2)),
        )

    @classmethod
    def quick_run(cls) -> Config:
        return cls(
            True,
            ("S", "T"),
            "T",
            4.0,
            10.0,
            1,
            ("T",),
            3,
            2,
            (50, 200, 500),
            (50, 200, 500),
            "T",
            1,
            (1600, 1200),
            (("T", 1),),
        )


@dataclass
class Report:
    """Markdown sections, JSON data and figures of one run."""

    out: Path
    sections: list[tuple[str, str, str]] = field(default_factory=list)  # (key, title, md)
    data: dict = field(default_factory=dict)
    figures: list[str] = field(default_factory=list)

    def add(self, title: str, markdown: str, key: str, data) -> None:
        """Add a section (replacing an earlier one of the same key)."""
        self.sections = [x for x in self.sections if x[0] != key]
        self.sections.append((key, title, markdown))
        self.data[key] = _jsonable(data)
        print(f"\n## {title}\n\n{markdown}\n", flush=True)
        self.write()

    def write(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self.data["sections"] = [list(x) for x in self.sections]
        self.data["figures"] = list(self.figures)
        (self.out / "benchmark.json").write_text(json.dumps(self.data, indent=1, default=str))
        (self.out / "benchmark.md").write_text(self.markdown())

    def merge(self, other: Path) -> None:
        """Take the sections (and their data) of another run's folder that this one lacks,
        e.g. a part of the suite run in parallel with ``--only ... --out DIR``."""
        path = other / "benchmark.json"
        if not path.is_file():
            log.warning("nothing to merge from %s", other)
            return
        data = json.loads(path.read_text())
        mine = {x[0] for x in self.sections}
        for key, title, md in data.get("sections", []):
            if key not in mine:
                self.sections.append((key, title, md))
                self.data[key] = data.get(key)
        for fig in data.get("figures", []):
            if (other / fig).is_file() and fig not in self.figures:
                shutil.copy(other / fig, self.out / fig)
                self.figures.append(fig)

    def markdown(self, level: int = 2) -> str:
        head = "#" * level
        order = sorted(self.sections, key=lambda s: _priority(s[0], self.data.get("main")))
        parts = [f"{head} {t}\n\n{m}\n" for _, t, m in order]
        return "\n".join(parts)


ORDER = (  # the realistic family's tables first (the headline, issue 11), then the poster scenes'
    "targets",
    "realistic",
    "lookalike",
    "main",
    "cost_table",
    "index_cost",
    "table1_2",
    "table2",
    "table3",
    "extraction",
    "colmap_peer",
    "li_p2f",
    "cheng_vfgf",
    "real",
    "clip",
    "methods_",
)


def _priority(key: str, main: str | None) -> int:
    """Markdown order: targets, the realistic streets, the main scene's methods, cost, the
    papers' tables, peers …"""
    if main and key == f"methods_{main}":
        return ORDER.index("main")
    return next((i for i, k in enumerate(ORDER) if key.startswith(k)), len(ORDER))


def _jsonable(obj):
    if is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (np.floating, np.integer)):
        return _jsonable(obj.item())
    if isinstance(obj, Path):
        return str(obj)
    return obj


# ----------------------------------------------------------------------------- context


class Bench:
    """Scenes, localizers and the outcomes measured so far."""

    def __init__(self, cfg: Config, report: Report) -> None:
        self.cfg, self.report = cfg, report
        self.scenes: dict[str, Scene] = {}
        self._locs: dict[tuple[str, int], Localizer] = {}
        self.method_rows: dict[str, list[MethodRow]] = {}  # scene label → rows
        self.outcomes: dict[tuple[str, str], list[Outcome]] = {}  # (scene, label) → outcomes
        self.builds: dict[str, dict[str, BuildCost]] = {}
        self.also: list[Path] = []  # folders of parts run in parallel, merged into the report

    def scene(self, label: str) -> Scene:
        if label not in self.scenes:
            spec = FIXTURE if label == "T" else {s.label: s for s in size_series()}[label].spec
            t = time.perf_counter()
            self.scenes[label] = get_scene(spec)
            log.info("scene %s ready (%.0f s)", label, time.perf_counter() - t)
        return self.scenes[label]

    def localizer(self, label: str, clusters: int = 50) -> Localizer:
        key = (label, clusters)
        if key not in self._locs:
            if len(self._locs) >= 3:  # keep memory bounded (the 1M-view index is ~1 GB)
                self._locs.pop(next(iter(self._locs)))
            scene = self.scene(label)
            self._locs[key] = Localizer.open(
                scene.root, index_params=IndexParams(clusters=clusters), cache_dir=INDEX_CACHE
            )
        return self._locs[key]

    def queries(self, label: str) -> list[Query]:
        return scene_queries(self.scene(label), self.localizer(label))

    def views(self, label: str) -> int:
        return int(self.localizer(label).model.num_views)


def _budgeted(
    loc: Localizer, queries: list[Query], params: LocalizeParams, budget: float, min_queries: int
) -> tuple[list[Outcome], str]:
    """Run the positives (then a share of the negatives) within ``budget`` seconds of
    matching: the first query's time decides how many run. Returns (outcomes, note)."""
    pos = [q for q in queries if not q.negative]
    neg = [q for q in queries if q.negative]
    first = run_queries([(loc, pos[0])], params)
    per = first[0].match_ransac_seconds
    n = int(min(len(pos), max(min_queries, budget // max(per, 1e-3))))
    if first[0].crashed:
        n = min(len(pos), min_queries)
    rest = run_queries([(loc, q) for q in pos[1:n]], params)
    n_neg = len(neg) if n == len(pos) else min(len(neg), max(1, n // 4))
    negs = run_queries([(loc, q) for q in neg[:n_neg]], params)
    note = "" if n == len(pos) else f" ({n}/{len(pos)} queries: time budget)"
    return first + rest + negs, note


def method_variants() -> list[tuple[str, LocalizeParams]]:
    """Every method of cwloc.methods.METHODS with known intrinsics, plus cw estimating f."""
    out = []
    for name in available_methods():
        try:
            out.append((name if name != "cw" else "cw (P3P)", LocalizeParams(method=name)))
        except CwlocError as err:
            log.warning("method %s skipped: %s", name, err)
        if name == "cw":
            out.append(("cw (focal estimated)", LocalizeParams(method="cw", focal_mode="estimate")))
    return out


# ----------------------------------------------------------------------------- sections


def section_sizes(b: Bench) -> None:
    """Table 4 layout per scene of the size series that is ready (generated), with index
    build/reload cost; scenes still being generated elsewhere wait for section_sizes_rest."""
    spec = {s.label: s.spec for s in size_series()}
    ready = [x for x in b.cfg.sizes if x not in spec or scene_ready(spec[x])]
    _sizes(b, ready)


def section_sizes_rest(b: Bench) -> None:
    """The remaining scenes of the size series (waits for their generation)."""
    _sizes(b, [x for x in b.cfg.sizes if x not in b.method_rows])


def _sizes(b: Bench, labels: list[str]) -> None:
    for label in labels:
        b.builds[label] = measure_build(b.scene(label).root)  # builds the cached index
        loc = b.localizer(label)
        rows = []
        for name, params in method_variants():
            core = name in CORE
            if not core and label not in b.cfg.all_methods:
                continue
            budget = b.cfg.core_budget if core else b.cfg.method_budget
            outs, note = _budgeted(loc, b.queries(label), params, budget, b.cfg.min_queries)
            b.outcomes[(label, name)] = outs
            rows.append(summarize(name + note, outs, method=name))
        b.method_rows[label] = rows
        b.report.add(
            f"Methods on scene {label} ({_scene_desc(b, label)})",
            method_table(rows),
            f"methods_{label}",
            {"scene": _scene_info(b, label), "rows": rows},
        )


def _scene_info(b: Bench, label: str) -> dict:
    s = b.scene(label)
    return {
        "label": label,
        "root": s.root,
        "spec": s.spec,
        "views": b.views(label),
        "stats": {k: v for k, v in s.stats.items() if k != "seconds"},
    }


def _scene_desc(b: Bench, label: str) -> str:
    s = b.scene(label)
    return (
        f"{b.views(label):,} views, {s.spec.num_model_images} images, "
        f"{s.spec.num_facades} facades of which {s.spec.reused_facades} reused, "
        f"{s.spec.num_queries} queries + {s.spec.num_negatives} negatives"
    )


def measure_build(root: Path, clusters: int = 50) -> dict[str, BuildCost]:
    """Fresh build, then a cached reload, each in a child process (clusters 50)."""
    build = run_child("build", root, INDEX_CACHE, clusters)
    reload = run_child("reload", root, INDEX_CACHE, clusters)
    return {"build": build, "reload": reload}


def section_index_cost(b: Bench) -> None:
    rows = []
    for label, cost in b.builds.items():
        bd, rl = cost["build"], cost["reload"]
        per_view = (bd.peak_rss_mb - bd.baseline_rss_mb) * 2**20 / bd.views
        rows.append(
            [
                label,
                f"{bd.views:,}",
                str(bd.clusters),
                fmt(bd.open_seconds),
                fmt(bd.cpu_seconds),
                fmt(bd.build_seconds),
                fmt(bd.open_seconds / bd.views * 1e6),
                fmt(rl.open_seconds),
                fmt(bd.peak_rss_mb),
                fmt(per_view),
                fmt(bd.array_mb * 2**20 / bd.views),
                fmt(rl.peak_rss_mb),
            ]
        )
    md = table(
        [
            "scene",
            "views",
            "clusters",
            "open from scratch s (read model + build)",
            "same, CPU s",
            "index build s",
            "s per 1M views",
            "cached reload s",
            "build peak RSS MB",
            "build peak bytes / view",
            "index arrays bytes / view",
            "reload peak RSS MB",
        ],
        rows,
    )
    b.report.add(
        "Index build, reload and memory (one thread, fresh child process)",
        md,
        "index_cost",
        b.builds,
    )


def section_clusters(b: Bench) -> None:
    """Díaz & Fowlkes Tables 1 and 2: clusters 1 / 50 / 500 / one per image, exhaustive vs cw."""
    label = b.cfg.main
    n_img = b.scene(label).spec.num_model_images
    settings: dict[int, list[str]] = {}
    for name, want in (("1", 1), ("50", 50), ("500", 500), ("one per image", 0)):
        settings.setdefault(n_img if want == 0 else min(want, n_img), []).append(name)
    rows = []
    for eff, names in settings.items():
        name = " = ".join(names)
        loc = b.localizer(label, 0 if eff == n_img else eff)
        queries = [q for q in b.queries(label) if not q.negative][: b.cfg.clusters_queries]
        for method in ("exhaustive", "cw"):
            params = LocalizeParams(method=method)
            outs, note = _budgeted(loc, queries, params, b.cfg.method_budget, b.cfg.min_queries)
            label_c = f"{name} ({loc.index.num_clusters})"
            rows.append((label_c, method + note, summarize(method, outs)))
    t1, t2 = clusters_tables(rows)
    b.report.add(
        f"Díaz & Fowlkes Table 1 — clusters, exhaustive vs cluster-wise (scene {label}, "
        f"{len(queries)} queries)",
        t1,
        "table1_2",
        rows,
    )
    b.report.add(f"Díaz & Fowlkes Table 2 — time per stage (scene {label})", t2, "table2", [])


def section_recognition_anytime(b: Bench) -> None:
    """Díaz & Fowlkes Table 3 (location recognition at N_F) and Figure 3 (anytime: N_F and N_B)."""
    label = b.cfg.main
    loc = b.localizer(label)
    queries = [q for q in b.queries(label) if not q.negative][: b.cfg.anytime_queries]
    nf_runs, nb_runs = {}, {}
    for n_f in sorted({*b.cfg.nf_values, 50, 100, 200, 500, ALL_FEATURES}):
        nf_runs[n_f] = run_queries([(loc, q) for q in queries], LocalizeParams(n_f=n_f))
    for n_b in b.cfg.nb_values:
        nb_runs[n_b] = (
            nf_runs[200]
            if n_b == 200
            else run_queries([(loc, q) for q in queries], LocalizeParams(n_b=n_b))
        )
    rec_rows = [
        recognition("all" if n == ALL_FEATURES else str(n), nf_runs[n])
        for n in (50, 100, 200, 500, ALL_FEATURES)
    ]
    b.report.add(
        f"Díaz & Fowlkes Table 3 — location recognition (scene {label}, cw, ranked by matched "
        "points per model image)",
        recognition_table(rec_rows),
        "table3",
        rec_rows,
    )
    series = []
    for name, runs in (
        ("N_F (N_B=200)", {n: nf_runs[n] for n in b.cfg.nf_values}),
        ("N_B (N_F=200)", nb_runs),
    ):
        rows = {n: summarize(str(n), o) for n, o in runs.items()}
        series.append(
            Series(
                name,
                [r.match_ransac_median for r in rows.values()],
                [r.localized for r in rows.values()],
                dashed=name.startswith("N_B"),
                notes=[str(n) for n in rows],
            )
        )
    path = plot(
        series,
        Axes(
            f"Anytime (Díaz & Fowlkes Fig. 3): photos localized vs time, scene {label}, "
            f"{len(queries)} queries",
            "median match+RANSAC seconds per photo",
            "photos localized",
        ),
        b.report.out / "fig3_anytime.png",
    )
    b.report.figures.append(path.name)
    b.report.data["fig3"] = _jsonable({s.label: {"x": s.x, "y": s.y, "n": s.notes} for s in series})


def section_extraction(b: Bench) -> None:
    """SIFT options: first_octave −1 / 0 × max_image_size 1024 / 1600 / 3200, on high-res
    renders of the queries (same ground truth, focal scaled with the size), in one pass at
    that size (``coarse_image_size`` 0: the anytime passes would stop at their first size,
    whatever the option)."""
    label = b.cfg.extraction_scene
    scene, loc = b.scene(label), b.localizer(label)
    queries = hires_queries(b, label, b.cfg.extraction_queries)
    rows, data = [], []
    for octave in (-1, 0):
        for size in (1024, 1600, 3200):
            p = LocalizeParams(first_octave=octave, max_image_size=size, coarse_image_size=0)
            outs = run_queries([(loc, q) for q in queries], p)
            r = summarize(f"octave {octave}, max {size}", outs)
            feats = float(np.median([o.counts.get("features", 0) for o in outs]))
            rows.append(
                [
                    str(octave),
                    str(size),
                    fmt(feats),
                    ms(r.sift_median),
                    f"{r.localized}/{r.queries}",
                    fmt(r.mean_inliers, 4),
                    fmt(r.error_median),
                    ms(r.match_ransac_median),
                ]
            )
            data.append({"first_octave": octave, "max_image_size": size, "row": r})
    w, h = b.cfg.extraction_size
    md = table(
        [
            "first_octave",
            "max_image_size",
            "features",
            "SIFT ms (median)",
            "localized (cw)",
            "mean inliers",
            "median error (m)",
            "match+RANSAC ms",
        ],
        rows,
    )
    b.report.add(
        f"Query SIFT options ({len(queries)} queries of scene {label} rendered at "
        f"{w}×{h}; model built at {scene.spec.width}×{scene.spec.height})",
        md,
        "extraction",
        data,
    )


def hires_queries(b: Bench, label: str, count: int) -> list[Query]:
    """The first ``count`` queries re-rendered at the configured size (cached PNGs)."""
    from cwloc.model.camera import Intrinsics
    from cwloc_scenes.synth import Pose, build_world, photometric, render, write_png

    scene = b.scene(label)
    w, h = b.cfg.extraction_size
    f = scene.spec.focal * w / scene.spec.width
    spec = replace(scene.spec, width=w, height=h, focal=f)
    folder = BENCH_CACHE / "hires" / f"{scene.spec.name}-{scene.spec.key()}-{w}x{h}"
    folder.mkdir(parents=True, exist_ok=True)
    world = None
    out = []
    for i, q in enumerate([q for q in b.queries(label) if not q.negative][:count]):
        path = folder / q.name
        if not path.is_file():
            world = world or build_world(scene.spec)
            img, _ = render(world, Pose(q.gt[:, :3], q.gt[:, 3]), spec, ss=1)
            write_png(path, photometric(img, np.random.default_rng([scene.spec.seed, 7, i])))
        intr = Intrinsics("PINHOLE", w, h, (f, f, w / 2, h / 2))
        out.append(Query(path, q.gt, intr, 1.0, q.relevant))
    return out


def section_peer(b: Bench) -> None:
    """COLMAP registration per photo vs cw on the same queries."""
    from .colmap import register

    rows, data = [], []
    for label, count in b.cfg.peer:
        scene = b.scene(label)
        queries = [q for q in b.queries(label) if not q.negative][:count]
        cw_outs = run_queries([(b.localizer(label), q) for q in queries], LocalizeParams())
        cw = {o.query: o for o in cw_outs}
        peers = [register(q, scene.sparse, scene.database) for q in queries]
        for p in peers:
            c = cw.get(p.query)
            speedup = p.after_sift_cpu / c.match_ransac_cpu if c else float("nan")
            rows.append(
                [
                    label,
                    p.query,
                    fmt(p.registered),
                    fmt(p.center_error),
                    ms(p.sift_seconds),
                    ms(p.match_seconds),
                    ms(p.register_seconds),
                    ms(c.match_ransac_seconds) if c else "—",
                    ms(p.after_sift_cpu),
                    ms(c.match_ransac_cpu) if c else "—",
                    fmt(c.center_error) if c else "—",
                    fmt(speedup),
                ]
            )
            data.append(
                {
                    "scene": label,
                    "peer": p,
                    "cw_seconds": c.match_ransac_seconds if c else None,
                    "speedup": speedup,
                }
            )
    md = table(
        [
            "scene",
            "query",
            "COLMAP registered",
            "COLMAP error (m)",
            "COLMAP SIFT ms",
            "COLMAP match+verify ms",
            "COLMAP register ms",
            "cw match+RANSAC ms",
            "COLMAP CPU ms (no SIFT)",
            "cw CPU ms",
            "cw error (m)",
            "× faster (CPU, no SIFT)",
        ],
        rows,
    )
    b.report.add(
        "COLMAP registration (pycolmap: extract into a database copy, match against "
        "every model image, register_next_image with the model fixed; 1 thread)",
        md,
        "colmap_peer",
        data,
    )


def section_real(b: Bench) -> None:
    """Sacre Coeur leave-one-out: the Table-4 layout with relative errors."""
    from .real import leave_one_out

    if not SACRE_COEUR.is_dir():
        b.report.add(
            "Real photos (Sacre Coeur, leave-one-out)",
            f"skipped: {SACRE_COEUR} absent",
            "real",
            None,
        )
        return
    loos = leave_one_out(SACRE_COEUR, BENCH_CACHE / "sacre_coeur")
    loos = loos[:3] if b.cfg.quick else loos
    jobs = [(Localizer.open(x.workspace, cache_dir=INDEX_CACHE), x.query) for x in loos]
    jobs = [(loc, replace(q, unit=100 * q.unit)) for loc, q in jobs]  # errors in % of extent
    rows = []
    for name, params in method_variants():
        if b.cfg.quick and name not in (*CORE, "cw (focal estimated)"):
            continue
        rows.append(summarize(name, run_queries(jobs, params), method=name))
    rec = recognition("200", run_queries(jobs, LocalizeParams()))
    md = method_table(rows, unit="% of extent", recall=False)
    md += "\n\nLocation recognition (cw, N_F = 200): " + ", ".join(
        f"top-{k} {fmt(v)}" for k, v in rec.top.items()
    )
    views = [loc.model.num_views for loc, _ in jobs]
    b.report.add(
        f"Real photos: Sacre Coeur leave-one-out ({len(jobs)} photos, reduced models of "
        f"{min(views):,}–{max(views):,} views; centre error in % of the scene extent)",
        md,
        "real",
        {"rows": rows, "recognition": rec},
    )


# ----------------------------------------------------------------------------- cost vs size


def _row(b: Bench, label: str, method: str) -> MethodRow | None:
    for r in b.method_rows.get(label, []):
        if r.extra.get("method") == method or r.label == method:
            return r
    return None


def section_cost_figures(b: Bench) -> None:
    labels = [x for x in b.cfg.sizes if x in b.method_rows]
    labels.sort(key=b.views)
    views = [b.views(x) for x in labels]
    series = []
    for method in ("cw (P3P)", "global"):
        rows = [_row(b, x, method) for x in labels]
        series.append(
            Series(
                f"{method.split()[0]} match+RANSAC",
                views,
                [r.match_ransac_median if r else math.nan for r in rows],
            )
        )
        series.append(
            Series(
                f"{method.split()[0]} match+RANSAC CPU",
                views,
                [r.cpu_median if r else math.nan for r in rows],
            )
        )
        stages = [s for s in rows[0].stage_median] if rows and rows[0] else []
        for s in stages:
            series.append(
                Series(
                    f"{method.split()[0]} {s}",
                    views,
                    [r.stage_median.get(s, math.nan) if r else math.nan for r in rows],
                    dashed=True,
                )
            )
    b.report.figures.append(plot(series, STAGES_AXES, b.report.out / "cost_stages.png").name)
    bl = [x for x in labels if x in b.builds]
    bv = [b.builds[x]["build"].views for x in bl]
    idx = [
        Series("index build s (engine)", bv, [b.builds[x]["build"].build_seconds for x in bl]),
        Series("open from scratch s", bv, [b.builds[x]["build"].open_seconds for x in bl]),
        Series("cached reload s", bv, [b.builds[x]["reload"].open_seconds for x in bl]),
        Series(
            "build peak RSS GB",
            bv,
            [b.builds[x]["build"].peak_rss_mb / 1024 for x in bl],
            dashed=True,
        ),
        Series(
            "index arrays GB", bv, [b.builds[x]["build"].array_mb / 1024 for x in bl], dashed=True
        ),
    ]
    b.report.figures.append(plot(idx, INDEX_AXES, b.report.out / "cost_index.png").name)
    b.report.data["cost_vs_size"] = _jsonable(
        {
            "labels": labels,
            "views": views,
            "series": {s.label: s.y for s in series + idx},
        }
    )
    rows = []
    for x, v in zip(labels, views, strict=True):
        for method in ("cw (P3P)", "global"):
            r = _row(b, x, method)
            if r:
                rows.append(
                    [
                        x,
                        f"{v:,}",
                        method,
                        ms(r.sift_median),
                        *[
                            ms(r.stage_median.get(s, math.nan))
                            for s in ("forward", "ratio_test", "back_matching", "ransac")
                        ],
                        ms(r.match_ransac_median),
                        ms(r.cpu_median),
                        f"{r.localized}/{r.queries}",
                    ]
                )
    md = table(
        [
            "scene",
            "views",
            "method",
            "SIFT ms",
            "forward ms",
            "ratio_test ms",
            "back_matching ms",
            "ransac ms",
            "match+RANSAC ms",
            "match+RANSAC CPU ms",
            "localized",
        ],
        rows,
    )
    md += "\n\n![time per stage](cost_stages.png) ![index cost](cost_index.png)"
    b.report.add("Cost vs model size (medians per photo)", md, "cost_table", [])


# ----------------------------------------------------------------------------- targets


def section_targets(b: Bench) -> None:
    for other in b.also:
        b.report.merge(other)
    rows: list[TargetRow] = []
    main = b.cfg.main if b.cfg.main in b.method_rows else None
    cw = _row(b, main, "cw (P3P)") if main else None
    gl = _row(b, main, "global") if main else None
    big = main is not None and b.views(main) >= 100_000
    tag = f" ({main}, {b.views(main):,} views)" if main else ""
    rows.append(
        TargetRow(
            f"≥100k views: cw localizes ≥ global{tag}",
            "#2",
            f"{cw.localized} vs {gl.localized}" if cw and gl else "—",
            (cw.localized >= gl.localized) if cw and gl and big else None,
        )
    )
    timed = _time_target(f"≥100k views: cw median match+RANSAC ≤ 0.3 s{tag}", "#2", cw, 0.3)
    rows.append(timed if big else replace(timed, met=None))
    rows += _build_targets(b)
    million = [x for x in b.method_rows if b.views(x) >= 1_000_000]
    xl = _row(b, million[0], "cw (P3P)") if million else None
    xtag = f" ({million[0]}, {b.views(million[0]):,} views)" if million else ""
    rows.append(_time_target(f"≥1M views: cw median match+RANSAC ≤ 0.15 s{xtag}", "#6", xl, 0.15))
    rows.append(_growth_target(b))
    rows.append(_speed_vs_global(b, main, cw, gl))
    rows.append(_speed_vs_colmap(b))
    b.report.add("Targets: target / measured / met?", targets_table(rows), "targets", rows)


def _time_target(name: str, issue: str, row: MethodRow | None, limit: float) -> TargetRow:
    """Judged on process CPU time (the machine is shared); wall time and stages shown."""
    if row is None:
        return TargetRow(name, issue, "—", None)
    stages = ", ".join(f"{k} {ms(v)}" for k, v in row.stage_median.items())
    return TargetRow(
        name,
        issue,
        f"CPU {ms(row.cpu_median)} ms; wall {ms(row.match_ransac_median)} ms ({stages} ms)",
        row.cpu_median <= limit,
    )


def _build_targets(b: Bench) -> list[TargetRow]:
    if not b.builds:
        return [TargetRow("index build / reload", "#2 #6", "—", None)]
    label = max(b.builds, key=lambda x: b.builds[x]["build"].views)
    bd, rl = b.builds[label]["build"], b.builds[label]["reload"]
    per_m = bd.cpu_seconds / bd.views * 1e6
    wall_m = bd.open_seconds / bd.views * 1e6
    tag = f" ({label}, {bd.views:,} views)"
    per_view = (bd.peak_rss_mb - bd.baseline_rss_mb) * 2**20 / bd.views
    detail = (
        f"CPU {fmt(per_m)} s per 1M views (wall {fmt(wall_m)}); read model + build "
        f"{fmt(bd.open_seconds)} s wall, engine build alone {fmt(bd.build_seconds)} s"
    )
    return [
        TargetRow(f"index build ≤ 2 min per 1M views{tag}", "#2", detail, per_m <= 120),
        TargetRow(f"index build ≤ 60 s per 1M views{tag}", "#6", detail, per_m <= 60),
        TargetRow(
            f"cached reload ≤ 5 s{tag}", "#2", f"{fmt(rl.open_seconds)} s", rl.open_seconds <= 5
        ),
        TargetRow(
            f"cached reload ≤ 3 s{tag}", "#6", f"{fmt(rl.open_seconds)} s", rl.open_seconds <= 3
        ),
        TargetRow(
            f"peak memory stated per view{tag}",
            "#6",
            f"{fmt(per_view)} B/view over the baseline (peak RSS {fmt(bd.peak_rss_mb)} MB; "
            f"index arrays {fmt(bd.array_mb * 2**20 / bd.views)} B/view)",
            True,
        ),
    ]


def _growth_target(b: Bench) -> TargetRow:
    labels = sorted(b.method_rows, key=b.views)
    name = "cw match+RANSAC grows ≤ ×3 from 10k to 1M views"
    if len(labels) < 2 or b.views(labels[-1]) < 1_000_000:
        return TargetRow(name, "#6", "—", None)
    lo, hi = _row(b, labels[0], "cw (P3P)"), _row(b, labels[-1], "cw (P3P)")
    growth = hi.cpu_median / lo.cpu_median
    return TargetRow(
        f"{name} ({labels[0]} {b.views(labels[0]):,} → {labels[-1]} {b.views(labels[-1]):,})",
        "#6",
        f"×{fmt(growth)} (CPU {ms(lo.cpu_median)} → {ms(hi.cpu_median)} ms)",
        growth <= 3,
    )


def _speed_vs_global(b: Bench, main, cw: MethodRow | None, gl: MethodRow | None) -> TargetRow:
    name = f"cw ≥ 3× faster than global at equal or better recall (repeated facades, {main})"
    if not (cw and gl):
        return TargetRow(name, "#6", "—", None)
    speed = gl.cpu_median / cw.cpu_median
    key = "0.5m_5deg"
    ok = speed >= 3 and cw.recall[key] >= gl.recall[key]
    return TargetRow(
        name,
        "#6",
        f"×{fmt(speed)}; recall (0.5 m, 5°) cw {fmt(cw.recall[key])} vs "
        f"global {fmt(gl.recall[key])}",
        ok,
    )


def _speed_vs_colmap(b: Bench) -> TargetRow:
    return _colmap_target(b.report.data.get("colmap_peer") or [])


def _colmap_target(data: list[dict]) -> TargetRow:
    speeds = [d["speedup"] for d in data if d.get("speedup") is not None]
    name = "cw ≥ 50× faster per photo than COLMAP registration (no SIFT on either side)"
    if not speeds:
        return TargetRow(name, "#6", "—", None)
    med = float(np.median(speeds))
    return TargetRow(
        name,
        "#6",
        f"median ×{fmt(med)} (min ×{fmt(min(speeds))}) over {len(speeds)} photos",
        med >= 50,
    )


# ----------------------------------------------------------------------------- main


def environment() -> dict:
    import pycolmap

    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"],
        cwd=REPO,
        text=True,
        capture_output=True,
        check=False,
    ).stdout.strip()
    return {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": commit,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "pycolmap": pycolmap.__version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "load_average": [round(x, 1) for x in os.getloadavg()],
        "threads": 1,
        "methods": available_methods(),
    }


SECTIONS = [  # the central results first (the 1M-view scene as soon as it is generated)
    ("sizes", section_sizes),
    ("sizes_rest", section_sizes_rest),
    ("index", section_index_cost),
    ("cost", section_cost_figures),
    ("targets", section_targets),
    ("clusters", section_clusters),
    ("recognition", section_recognition_anytime),
    ("extraction", section_extraction),
    ("responsiveness", section_responsiveness),
    ("peer", section_peer),
    ("real", section_real),
    ("photo_camera", section_photo_camera),
    ("places", section_places),
    ("realistic", section_realistic),
    ("realistic_heldout", section_realistic_heldout),
    ("lookalike", section_lookalike),
    ("clip", section_clip),
    ("clip_heldout", section_clip_heldout),
    ("clip_fox", section_clip_fox),
    ("p2f", section_p2f),
    ("vfgf", section_vfgf),
    ("presets", section_presets),
    ("blender", section_blender),
    ("cluster", section_cluster),
    ("targets", section_targets),
]


def merge_runs(out: Path, others: list[Path]) -> None:
    """Merge the sections of parts run separately into ``out``'s report; the COLMAP target
    row is recomputed from the merged peer data."""
    data = json.loads((out / "benchmark.json").read_text())
    report = Report(
        out, [tuple(x) for x in data.get("sections", [])], data, list(data.get("figures", []))
    )
    for other in others:
        report.merge(other)
    rows = [TargetRow(**r) for r in report.data.get("targets") or []]
    if rows:
        peer = _colmap_target(report.data.get("colmap_peer") or [])
        rows = [peer if r.target == peer.target else r for r in rows]
        title = next(t for k, t, _ in report.sections if k == "targets")
        report.add(title, targets_table(rows), "targets", rows)
    report.write()


def redraw(results: Path) -> None:
    """Draw the figures again from a finished run's benchmark.json."""
    data = json.loads((results / "benchmark.json").read_text())
    fig3 = data.get("fig3") or {}
    series = [Series(k, v["x"], v["y"], k.startswith("N_B"), v["n"]) for k, v in fig3.items()]
    if series:
        scene = data.get("main")
        title = f"Anytime (Díaz & Fowlkes Fig. 3): photos localized vs time, scene {scene}"
        plot(
            series,
            Axes(title, "median match+RANSAC seconds per photo", "photos localized"),
            results / "fig3_anytime.png",
        )
    cost = data.get("cost_vs_size") or {}
    views, named = cost.get("views", []), cost.get("series", {})
    nan = float("nan")
    stage = [
        Series(
            k, views, [nan if v is None else v for v in y], not k.endswith(("match+RANSAC", "CPU"))
        )
        for k, y in named.items()
        if k.startswith(("cw ", "global "))
    ]
    index = [
        Series(k, views, [nan if v is None else v for v in y], "GB" in k)
        for k, y in named.items()
        if not k.startswith(("cw ", "global "))
    ]
    if stage:
        plot(stage, STAGES_AXES, results / "cost_stages.png")
    if index:
        plot(index, INDEX_AXES, results / "cost_index.png")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few minutes, on the tests' scene")
    ap.add_argument(
        "--only", nargs="+", choices=[n for n, _ in SECTIONS], help="run these sections only"
    )
    ap.add_argument("--out", type=Path, help="results folder (default results/ or results/quick/)")
    ap.add_argument(
        "--update-readme",
        action="store_true",
        help="write the tables into README.md's '## Benchmark' section (with --only: just "
        "those sections' tables)",
    )
    ap.add_argument(
        "--also",
        nargs="+",
        type=Path,
        metavar="DIR",
        help="merge the sections of parts run in parallel (--only ... --out DIR) at 'targets'",
    )
    ap.add_argument(
        "--readme-from",
        type=Path,
        metavar="RESULTS",
        help="only rewrite README's benchmark section from a finished run's folder",
    )
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap.parse_args(argv)


def run(
    cfg: Config, out: Path, only: list[str] | None = None, also: list[Path] | None = None
) -> Report:
    report = Report(out)
    report.data["environment"] = environment()
    report.data["config"] = _jsonable(cfg)
    report.data["main"] = cfg.main
    b = Bench(cfg, report)
    b.also = list(also or [])
    for name, fn in SECTIONS:
        if only and name not in only:
            continue
        t = time.perf_counter()
        log.info("section %s", name)
        try:
            fn(b)
        except Exception as err:  # one broken section must not lose the others
            log.exception("section %s failed", name)
            report.add(f"Section {name}: FAILED", f"`{type(err).__name__}: {err}`", name, None)
        report.data.setdefault("section_seconds", {})[name] = time.perf_counter() - t
        report.write()
    return report


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.readme_from:
        if args.also:
            merge_runs(args.readme_from, args.also)
        redraw(args.readme_from)
        update_readme(REPO / "README.md", args.readme_from, "scripts/dev bench")
        return 0
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(message)s",
    )
    cfg = Config.quick_run() if args.quick else Config.full()
    out = args.out or (REPO / "results" / ("quick" if args.quick else ""))
    command = "scripts/dev bench" + (" --quick" if args.quick else "")
    t = time.perf_counter()
    report = run(cfg, out, args.only, args.also)
    report.data["command"] = command
    report.data["seconds"] = time.perf_counter() - t
    report.data["environment"]["load_average_end"] = [round(x, 1) for x in os.getloadavg()]
    report.write()
    if args.update_readme and args.only:
        command += " --only " + " ".join(args.only) + " --update-readme"
        # the run's own tables (a section's keys are not its --only name: peer -> colmap_peer)
        update_subsections(REPO / "README.md", out, [k for k, _, _ in report.sections], command)
    elif args.update_readme:
        update_readme(REPO / "README.md", out, command)
    print(
        f"\nwritten {out}/benchmark.md, benchmark.json, {', '.join(report.figures)} "
        f"in {time.perf_counter() - t:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
