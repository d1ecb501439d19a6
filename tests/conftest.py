"""Shared fixtures."""

import os
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # the Blender add-on package cwloc_addon lives at the root


@pytest.fixture
def blank_blend():
    """An empty Blender file (bpy as a module) with the cwloc add-on registered."""
    import bpy

    import cwloc_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    cwloc_addon.ensure_registered()
    return bpy.context


@pytest.fixture(scope="session", autouse=True)
def _test_cache(tmp_path_factory):
    """Index caches of the test run live in a folder of the run, never in ~/.cache."""
    os.environ["CWLOC_CACHE"] = str(tmp_path_factory.mktemp("cwloc-cache"))


@pytest.fixture(scope="session")
def scene():
    """The generated street scene (model, held-out queries with ground truth, negatives),
    cached across runs in .cache/scenes of the repository."""
    from cwloc_scenes.synth import demo_scene

    return demo_scene(REPO / ".cache" / "scenes")


@pytest.fixture(scope="session")
def localizer(scene):
    """The scene's model, indexed (default index parameters)."""
    from cwloc.localizer import Localizer

    return Localizer.open(scene.root)


@pytest.fixture(scope="session")
def intrinsics(scene):
    """The queries' cameras: {file name: Intrinsics}."""
    from cwloc.model.camera import read_intrinsics_file

    return read_intrinsics_file(scene.intrinsics_file)


class FacadePhoto(NamedTuple):
    photo: Path  # a photo of a reused facade alone: ambiguous, one candidate per place
    truth: np.ndarray  # its true cam_from_world (3, 4)
    table: Path  # an intrinsics file for it and the scene's queries


@pytest.fixture(scope="session")
def facade(scene, tmp_path_factory) -> FacadePhoto:
    """The first of the scene's photos that see nothing but one reused facade, rendered
    once per run, with the queries' camera."""
    from cwloc.model.camera import read_intrinsics_file
    from cwloc_scenes.synth import facade_only_views

    folder = tmp_path_factory.mktemp("facade")
    name, pose = next(iter(facade_only_views(scene.spec, folder).items()))
    camera = read_intrinsics_file(scene.intrinsics_file)[scene.queries[0].name]
    table = folder / "intrinsics.txt"
    table.write_text(scene.intrinsics_file.read_text() + camera.to_hloc(name) + "\n")
    return FacadePhoto(folder / name, np.hstack([pose.R, pose.t[:, None]]), table)


@pytest.fixture(scope="module")
def memo_features():
    """The photos' SIFT extracted once per module: tests that localize the same photos with
    other methods or parameters reuse the features (the same, pass for pass)."""
    import functools

    from cwloc import localizer as localizer_module

    extract = localizer_module.extract_gray

    @functools.lru_cache(maxsize=64)
    def cached(key, *args):
        return extract(cached.gray[key], *args)

    cached.gray = {}

    def extract_once(gray, *args):
        key = hash(gray.tobytes())
        cached.gray[key] = gray
        return cached(key, *args)

    mp = pytest.MonkeyPatch()
    mp.setattr(localizer_module, "extract_gray", extract_once)
    yield
    mp.undo()


_SHARED = [p / "shared" / "datasets" for p in REPO.parents]  # ../shared, as the benchmark
DATASETS = Path(os.environ.get("CWLOC_DATASETS")
                or next((d for d in _SHARED if d.is_dir()), _SHARED[0]))  # fmt: skip
REAL_FORMAT = 1  # bump when the way real-photo models are built changes


@pytest.fixture(scope="session")
def real_model():
    """``build(dataset, names, max_image_size)``: the workspace of the COLMAP model of those
    photos of ``DATASETS/dataset/images`` (read in place, never copied), built once with
    pycolmap and cached in .cache/real of the repository, keyed by the photos' content, the
    options and pycolmap's version. Skips the test when the dataset is absent."""
    import hashlib
    import json

    import pycolmap

    from cwloc_scenes.holdout import build_model

    def build(dataset: str, names: list[str], max_image_size: int | None = None) -> Path:
        images = DATASETS / dataset / "images"
        if not all((images / n).is_file() for n in names):
            pytest.skip(f"{images} not present (set CWLOC_DATASETS to the datasets folder)")
        options = [REAL_FORMAT, pycolmap.__version__, max_image_size, sorted(names)]
        h = hashlib.sha256(json.dumps(options).encode())
        for name in sorted(names):
            h.update(hashlib.sha256((images / name).read_bytes()).digest())
        root = REPO / ".cache" / "real" / f"{dataset}-{h.hexdigest()[:16]}"
        return build_model(images, root, max_image_size, sorted(names))

    return build


def child_pids(pid: int) -> list[int]:
    """The pids of the live children of ``pid`` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry))
    return out


def unless_localized_expect_failure(result, truth, reason: str, center: float = 0.05) -> None:
    """For a photo whose localization depends on the build of the test scene (``reason``):
    a localized result is checked by the caller as any other (never a wrong camera, on
    every build); any other result is an expected failure, its reason saying whether the
    true pose (a candidate within ``center`` m) was listed."""
    if result.status == "localized":
        return
    from cwloc.model.camera import pose_errors, qvec_to_rotmat

    errors = [pose_errors(np.hstack([qvec_to_rotmat(np.array(c["qvec"])), np.c_[c["tvec"]]]),
                          truth)[0] for c in result.candidates]  # fmt: skip
    listed = "listed" if min(errors, default=np.inf) < center else "not listed"
    pytest.xfail(f"{reason}: {result.status}, the true pose {listed} ({len(errors)} candidates)")
