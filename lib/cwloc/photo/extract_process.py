"""SIFT extraction in a child process.

pycolmap's extractor holds Python's GIL for the whole extraction (0.5–20 s a photo), which
freezes a GUI whose engine work runs in a thread. A persistent child process running
``python -m cwloc.extract_process`` does the extraction instead; the thread only waits on a
pipe, which releases the GIL. Protocol on stdin/stdout: one JSON header line, then raw bytes.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time

import numpy as np

from cwloc.errors import CwlocError
from cwloc.photo.read import Features, extract_gray

log = logging.getLogger(__name__)


class ExtractionProcess:
    """A lazily started child process; thread-safe, restarted if it dies. ``cpu_seconds``
    sums the child's CPU time spent extracting (which this process's clock does not see)."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self.cpu_seconds = 0.0

    def _start(self) -> subprocess.Popen:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        return subprocess.Popen(
            [sys.executable, "-m", "cwloc.photo.extract_process"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )

    def extract(
        self, gray: np.ndarray, max_features: int, first_octave: int, max_image_size: int,
        device: str = "cpu",
    ) -> Features:  # fmt: skip
        gray = np.ascontiguousarray(gray, dtype=np.uint8)
        header = {"h": gray.shape[0], "w": gray.shape[1], "max_features": max_features,
                  "first_octave": first_octave, "max_image_size": max_image_size,
                  "device": device}  # fmt: skip
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                self._proc = self._start()
            try:
                self._proc.stdin.write(json.dumps(header).encode() + b"\n" + gray.tobytes())
                self._proc.stdin.flush()
                reply = json.loads(self._proc.stdout.readline())
                n = reply["n"]
                xy = np.frombuffer(_read(self._proc.stdout, n * 16), np.float64).reshape(n, 2)
                desc = np.frombuffer(_read(self._proc.stdout, n * 128), np.uint8).reshape(n, 128)
                self.cpu_seconds += float(reply["cpu"])
            except (OSError, ValueError, KeyError) as err:
                self.close_locked()
                raise CwlocError(f"feature extraction process failed ({err})") from None
        return Features(xy.copy(), desc.copy())

    def close_locked(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait()
            self._proc = None

    def close(self) -> None:
        with self._lock:
            self.close_locked()


def _read(stream, size: int) -> bytes:
    data = stream.read(size)
    if len(data) != size:
        raise ValueError("short read")
    return data


def main() -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 2
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    for line in iter(stdin.readline, b""):
        h = json.loads(line)
        gray = np.frombuffer(_read(stdin, h["h"] * h["w"]), np.uint8).reshape(h["h"], h["w"])
        cpu = time.process_time()
        feats = extract_gray(gray, h["max_features"], h["first_octave"], h["max_image_size"],
                             h["device"])  # fmt: skip
        reply = {"n": len(feats.xy), "cpu": time.process_time() - cpu}
        stdout.write(json.dumps(reply).encode() + b"\n")
        stdout.write(np.ascontiguousarray(feats.xy, np.float64).tobytes())
        stdout.write(np.ascontiguousarray(feats.descriptors, np.uint8).tobytes())
        stdout.flush()


if __name__ == "__main__":
    main()
