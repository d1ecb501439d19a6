"""Batches: bad photos do not stop them, their outputs are always written, ``--jobs N`` gives
the results of one process, a dead worker costs nothing, and memory does not grow per photo."""

import json
import os
import pickle
import select
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures.process import _ResultItem

import bpy
import cv2
import pytest
from conftest import child_pids
from faults import bad_photos, run_cli, run_script

from cwloc import batch as batch_module
from cwloc.params import LocalizeParams
from cwloc_addon import roots

FEATURES = "2048"
VOLATILE = ("timings",)  # the only fields allowed to differ between runs
PASS_TIMES = ("sift_seconds", "seconds", "cpu_seconds")  # a SIFT pass's own timings


def good_copies(scene, folder, count):
    """``count`` photos: links to the queries under new names (q0 … q5, round robin)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(count):
        q = scene.queries[i % len(scene.queries)]
        link = folder / f"good{i:03d}_{q.name}"
        link.symlink_to(q)
        out.append(link)
    return out


GOOD = 20  # copies of the queries in a batch, with ten bad photos between them (was 90:
# the checks are per photo, and 20 already repeat each query 3-4 times; suite time, issue 15)
TOTAL = GOOD + 10


@pytest.fixture(scope="module")
def batch(scene, tmp_path_factory):
    """GOOD good photos and 10 bad ones, interleaved."""
    folder = tmp_path_factory.mktemp("batch")
    good = good_copies(scene, folder / "good", GOOD)
    bad = list(bad_photos(scene.queries[0], folder / "bad").values())
    mirrored = folder / "bad" / "mirrored.png"  # the street seen in a mirror: no real camera
    cv2.imwrite(str(mirrored), cv2.imread(str(scene.queries[1]))[:, ::-1])
    # refused by the place check's guided matching, or else by the sanity check
    bad += [(scene.negatives[0], "inliers"), (mirrored, ("not beyond chance", "from behind"))]
    assert len(bad) == 10
    photos = list(good)
    for k, (path, _) in enumerate(bad):
        photos.insert(3 * k + 1, path)  # every third photo, from the second on
    return photos, {p.name: fragment for p, fragment in bad}, folder


def _check_batch(results, photos, bad):
    assert [r["name"] for r in results] == [p.name for p in photos]  # input order
    failed = {r["name"]: r for r in results if r["status"] != "localized"}
    assert set(failed) == set(bad), sorted(failed)
    for name, fragment in bad.items():
        fragments = fragment if isinstance(fragment, tuple) else (fragment,)
        assert any(f in failed[name]["reason"] for f in fragments), failed[name]
    by_source = {}
    for r in results:  # copies of one query: the very same result
        if r["name"] not in bad:
            key = r["name"].split("_", 1)[1]
            pose = (r["qvec"], r["tvec"], r["num_inliers"])
            assert by_source.setdefault(key, pose) == pose, r["name"]


@pytest.mark.slow
def test_a_batch_with_ten_bad_photos_in_two_processes(batch, scene, tmp_path):
    photos, bad, _ = batch
    out, poses = tmp_path / "r.json", tmp_path / "poses.txt"
    start = time.monotonic()
    run = run_cli("-q", "localize", scene.root, *photos, "--jobs", 2, "--max-features", FEATURES,
                  "--out", out, "--poses", poses)  # fmt: skip
    seconds = time.monotonic() - start
    assert run.returncode == 1, run.stderr[-3000:]  # some photos unusable, the batch done
    _check_batch(json.loads(out.read_text())["results"], photos, bad)
    assert len(poses.read_text().splitlines()) == GOOD
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("[")]
    assert len(lines) == TOTAL
    assert all(ln.startswith(f"[{i + 1}/{TOTAL}] ") for i, ln in enumerate(lines))
    print(f"{TOTAL} photos, --jobs 2: {seconds:.0f} s")


@pytest.mark.slow
def test_a_batch_with_ten_bad_photos_in_blender(batch, scene, tmp_path, blank_blend):
    photos, bad, _ = batch
    out, poses, blend = tmp_path / "r.json", tmp_path / "poses.txt", tmp_path / "out.blend"
    run = run_script("--model", scene.root, "--photos", *photos, "--max-features", FEATURES,
                     "--out", out, "--poses", poses, "--save", blend)  # fmt: skip
    assert run.returncode == 1, run.stderr[-3000:]
    _check_batch(json.loads(out.read_text())["results"], photos, bad)
    assert len(poses.read_text().splitlines()) == GOOD
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    cams = roots.localized_cameras(bpy.context.scene.cwloc.model_root)
    assert sorted(c.name for c in cams) == sorted(p.name for p in photos if p.name not in bad)


def _comparable(doc):
    out = []
    for r in doc["results"]:
        r = {k: v for k, v in r.items() if k not in VOLATILE}
        if "passes" in r:
            r["passes"] = [{k: v for k, v in p.items() if k not in PASS_TIMES} for p in r["passes"]]
        out.append(r)
    return out


def test_jobs_give_the_results_of_one_process(scene, tmp_path):
    bad = bad_photos(scene.queries[0], tmp_path / "bad")
    photos = [*scene.queries, *scene.negatives, bad["truncated.jpg"][0], bad["flat.png"][0]]
    docs = {}
    for jobs in (1, 3):
        out = tmp_path / f"jobs{jobs}.json"
        run = run_cli("-q", "localize", scene.root, *photos, "--jobs", jobs,
                      "--max-features", FEATURES, "--out", out)  # fmt: skip
        assert run.returncode == 1, run.stderr[-3000:]
        docs[jobs] = json.loads(out.read_text())
    assert _comparable(docs[1]) == _comparable(docs[3])
    assert {k: v for k, v in docs[1].items() if k != "results"} == {
        k: v for k, v in docs[3].items() if k != "results"
    }


def test_a_dead_worker_costs_nothing(scene, tmp_path):
    """SIGKILL a worker mid-batch (as the OOM killer would): every photo still gets its result."""
    photos = [*scene.queries, *scene.queries]
    out = tmp_path / "r.json"
    cmd = [sys.executable, "-m", "cwloc.cli", "localize", str(scene.root), *map(str, photos),
           "--jobs", "2", "--max-features", FEATURES, "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines, errors = [], []  # each pipe read by one thread (communicate() would race them)
    readers = [
        threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True),
        threading.Thread(target=lambda: errors.extend(proc.stderr), daemon=True),
    ]
    for reader in readers:
        reader.start()
    while not lines:  # the workers are running once the first result is printed
        assert proc.poll() is None, "".join(errors)
        time.sleep(0.05)
    workers = [c for c in child_pids(proc.pid) if "spawn_main" in _cmdline(c)]
    assert workers
    os.kill(workers[0], signal.SIGKILL)
    proc.wait(timeout=600)
    for reader in readers:
        reader.join()
    stderr = "".join(errors)
    assert proc.returncode == 0, stderr[-3000:]
    assert "worker process died" in stderr
    results = json.loads(out.read_text())["results"]
    assert [r["status"] for r in results] == ["localized"] * len(photos)


def test_a_result_crosses_the_pipe_in_one_atomic_write(scene, localizer, tmp_path, monkeypatch):
    """A worker's result travels as a file; only its name crosses the pool's pipe, in one
    write of at most PIPE_BUF bytes (atomic): a worker killed in the middle of a longer
    message would leave the parent waiting for the rest of it forever."""
    monkeypatch.setattr(batch_module, "_localizer", localizer)
    monkeypatch.setattr(batch_module, "_outbox", tmp_path)
    params = LocalizeParams(max_features=int(FEATURES))
    name = batch_module._localize(batch_module.Task(scene.queries[0], params, None))
    message = pickle.dumps(_ResultItem(0, None, name), pickle.HIGHEST_PROTOCOL)
    assert 4 + len(message) <= select.PIPE_BUF  # the pool's 4-byte length header included
    result = batch_module._collect(name)
    assert not os.listdir(tmp_path)  # read, then removed
    assert result.status == "localized"
    direct = localizer.localize(scene.queries[0], params)
    assert _comparable({"results": [result.to_json()]}) == _comparable(
        {"results": [direct.to_json()]}
    )


def _cmdline(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().decode(errors="replace")
    except OSError:
        return ""


_RSS = """
import json, os, sys, cwloc
from cwloc.localizer import Localizer
from cwloc.params import LocalizeParams
page = os.sysconf("SC_PAGE_SIZE") / 2**20
loc = Localizer.open(sys.argv[1])
params = LocalizeParams(max_features=2048)
rss = []
for photo in sys.argv[2:]:
    loc.localize(photo, params)
    with open("/proc/self/statm") as f:
        rss.append(int(f.read().split()[1]) * page)
print(json.dumps(rss))
"""


def test_memory_does_not_grow_per_photo(scene, tmp_path):
    bad = [p for p, _ in bad_photos(scene.queries[0], tmp_path / "bad").values()]
    cycle = [*scene.queries, *scene.negatives, *bad[:2]]
    photos = [cycle[i % len(cycle)] for i in range(50)]
    run = subprocess.run([sys.executable, "-c", _RSS, str(scene.root), *map(str, photos)],
                         capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    rss = json.loads(run.stdout.strip().splitlines()[-1])
    warm = rss[len(cycle) :]  # after one of each photo
    growth = warm[-1] - warm[0]
    print(f"RSS over 50 photos: {rss[0]:.0f} MB first, {warm[0]:.0f} → {warm[-1]:.0f} MB")
    assert growth < 30, rss  # MB over 40 photos: no per-photo leak
    assert max(warm) - min(warm) < 120, rss


def test_a_worker_that_dies_twice_on_one_photo_costs_that_photo_only(scene, tmp_path):
    """SIGKILL a worker, then the one the photo it was on is retried in: that photo is
    reported as an error (exit 1), every other photo is localized, in input order."""
    photos = good_copies(scene, tmp_path / "photos", 6)
    out = tmp_path / "r.json"
    cmd = [sys.executable, "-m", "cwloc.cli", "localize", str(scene.root), *map(str, photos),
           "--jobs", "2", "--max-features", FEATURES, "--out", str(out)]  # fmt: skip
    err = tmp_path / "stderr.txt"  # stdout is read by one thread alone (no communicate())
    with err.open("w") as err_file:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err_file, text=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    while not lines:  # the workers are running once the first result is printed
        assert proc.poll() is None, err.read_text()
        time.sleep(0.02)
    first = _workers(proc.pid)
    assert first
    os.kill(first[0], signal.SIGKILL)
    seen = set(first)
    while True:  # the pool restarts with one worker, for the photo that was running
        assert proc.poll() is None, err.read_text()
        new = [w for w in _workers(proc.pid) if w not in seen]
        if new:
            break
        time.sleep(0.01)
    assert len(new) == 1, new
    os.kill(new[0], signal.SIGKILL)
    proc.wait(timeout=600)
    reader.join()
    stderr = err.read_text()
    assert proc.returncode == 1, stderr[-3000:]
    results = json.loads(out.read_text())["results"]
    assert [r["name"] for r in results] == [p.name for p in photos]
    failed = [r for r in results if r["status"] != "localized"]
    assert len(failed) == 1, [(r["name"], r["status"]) for r in results]
    assert failed[0]["status"] == "error"
    assert "the worker process crashed on this photo" in failed[0]["reason"]
    assert failed[0]["name"] != photos[0].name  # the first photo was done before the kills
    line = next(ln for ln in lines if f"] {failed[0]['name']}:" in ln)
    assert "crashed" in line


def _workers(pid):
    return [c for c in child_pids(pid) if "spawn_main" in _cmdline(c)]
