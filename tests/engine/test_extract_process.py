"""SIFT in a child process gives the in-process features, leaves the GIL to other threads, and
its CPU time is counted in the pass records."""

import threading
import time

import numpy as np

from cwloc.localizer import Localizer
from cwloc.photo.extract_process import ExtractionProcess
from cwloc.photo.read import extract_gray, read_photo


def test_child_process_features_equal_in_process(scene):
    photo = read_photo(scene.queries[0])
    proc = ExtractionProcess()
    try:
        got = proc.extract(photo.gray, 4096, -1, 3200)
        again = proc.extract(photo.gray[:, ::-1], 4096, -1, 3200)  # the process is reused
    finally:
        proc.close()
    ref = extract_gray(photo.gray, 4096, -1, 3200)
    assert np.array_equal(got.xy, ref.xy) and np.array_equal(got.descriptors, ref.descriptors)
    assert len(again.xy) > 100
    assert proc.cpu_seconds > 0  # the child reports the CPU time its two extractions took


def test_pass_cpu_time_counts_the_extraction_process(scene, intrinsics):
    """With SIFT in the child process (Blender's default), a pass's ``cpu_seconds`` holds the
    child's SIFT time too: at least what the child spent (``time.process_time`` alone sees
    only this process, which waits on a pipe meanwhile)."""
    loc = Localizer.open(scene.root, isolate_extraction=True)
    try:
        q = scene.queries[0]
        result = loc.localize(q, intrinsics=intrinsics[q.name])
        child = loc._extraction.cpu_seconds
    finally:
        loc.close()
    assert result.localized and len(result.passes) == 1 and child > 0
    assert result.passes[0]["cpu_seconds"] >= child


def test_main_thread_keeps_running_during_extraction(scene):
    """A thread extracting through the child process leaves the GIL to the main thread: the
    main thread takes turns while each extraction is under way (in-process, pycolmap's
    extractor holds the GIL for the whole call). How long it may wait is measured by the
    benchmark (``scripts/dev bench --only responsiveness``), not here."""
    photo = read_photo(scene.queries[0])
    proc = ExtractionProcess()
    proc.extract(photo.gray[:64, :64], 512, -1, 3200)  # start the process outside the count
    inside = threading.Event()  # the worker is inside an extraction call
    done = threading.Event()
    turns = []  # main-thread turns taken during each call

    def work():
        for _ in range(3):
            turns.append(0)
            inside.set()
            proc.extract(photo.gray, 8192, -1, 3200)
            inside.clear()
        done.set()

    worker = threading.Thread(target=work)
    worker.start()
    while not done.is_set():
        time.sleep(0.005)
        if inside.is_set():
            turns[-1] += 1
    worker.join()
    proc.close()
    assert len(turns) == 3 and min(turns) >= 5, turns
