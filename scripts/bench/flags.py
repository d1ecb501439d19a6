"""The repetition flags (``cw/repetition.py``) against the realistic streets' ground truth:
per seed, the share of the model points on reused facades, on unique facades and elsewhere
(ground, street furniture) that the index flags repeated, and that look alike (the flag before
the copy test). A fresh index of each street (not the cache).

    PYTHONPATH=scripts .venv/bin/python -m bench.flags --seeds 0 1 2 3 4

Only the seeds the place check's constants are chosen on (0-4) should be used to choose."""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import cv2
import numpy as np

from cwloc.cw import repetition
from cwloc.cw.index import build_index, csr
from cwloc.model.reader import load_model, resolve_paths
from cwloc.params import IndexParams
from cwloc_scenes.street import build_street, street_scene
from cwloc_scenes.synth import World, off_surface_points

from .data import SCENES
from .realistic import BENCH_STREET


def surface_kinds(seed: int, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(on a reused facade, on a unique facade) per model point, by the generator's truth."""
    street = build_street(replace(BENCH_STREET, seed=seed))
    reused = np.zeros(len(street.design), dtype=bool)
    for surfaces in street.places.values():
        reused[surfaces] = True
    on_reused, on_unique = np.zeros(len(xyz), dtype=bool), np.zeros(len(xyz), dtype=bool)
    for k, surface in enumerate(street.world.surfaces):  # within 0.25 m, as the build keeps
        on = ~off_surface_points(World([surface], [], {}), xyz, tol=0.25)
        on_reused |= on & reused[k]
        on_unique |= on & street.unique[k]
    return on_reused & ~on_unique, on_unique & ~on_reused


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    args = ap.parse_args()
    for seed in args.seeds:
        scene = street_scene(replace(BENCH_STREET, seed=seed), SCENES)
        model = load_model(resolve_paths(scene.root))
        cpu = time.process_time()
        index = build_index(model, IndexParams())
        cpu = time.process_time() - cpu
        views, starts = csr(model.view_point, np.arange(model.num_views), model.num_points)
        cv2.setRNGSeed(index.params.cluster_seed)
        alike, _ = repetition.looks_alike(index.flann, index.descriptors, model.view_point,
                                          views[starts[:-1]], model.xyz, index.place_radius,
                                          index.params.nn_checks)  # fmt: skip
        reused, unique = surface_kinds(seed, model.xyz)
        other = ~reused & ~unique
        flag = index.point_repeated
        print(f"seed {seed} ({model.num_points} points, index {cpu:.1f} CPU s): repeated / "
              f"look alike: reused facades {flag[reused].mean():.3f} / {alike[reused].mean():.3f}, "
              f"unique facades {flag[unique].mean():.3f} / {alike[unique].mean():.3f}, "
              f"elsewhere {flag[other].mean():.3f} / {alike[other].mean():.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
