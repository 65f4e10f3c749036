"""What a fixed mmap threshold costs per decoded frame: run it with and without
`MALLOC_MMAP_THRESHOLD_=1048576` and compare (docs/reliability.md, resident memory).

    .venv/bin/python benchmarks/run_frame_alloc.py [--frames 300]

Decodes one 1920 x 1080 JPEG (quality 85) again and again into new arrays, as the RTSP
readers do, keeping the last three alive and taking a gray copy of each, as the detector
does. Prints wall and CPU time per frame and the minor page faults per frame. With the
threshold fixed, every frame's pages are faulted in afresh.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from machine import machine  # noqa: E402

_WARMUP = 20
_KEPT = 3  # frames alive at once: the readers' latest, the one in decode, the cycle's


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    if args.frames < 1:
        ap.error("--frames must be at least 1")
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8), (5, 5), 2)
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise SystemExit("could not encode the test frame")
    kept: list[np.ndarray] = []
    for _ in range(_WARMUP):
        kept = [*kept, cv2.imdecode(jpeg, cv2.IMREAD_COLOR)][-_KEPT:]
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(args.frames):
        frame = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
        cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        kept = [*kept, frame][-_KEPT:]
    wall = (time.perf_counter() - t0) / args.frames
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime) / args.frames
    sys_s = (r1.ru_stime - r0.ru_stime) / args.frames
    faults = (r1.ru_minflt - r0.ru_minflt) / args.frames
    threshold = os.environ.get("MALLOC_MMAP_THRESHOLD_", "dynamic")
    print(
        f"{machine()}; MALLOC_MMAP_THRESHOLD_ {threshold}: {1e3 * wall:.2f} ms per frame, "
        f"CPU {1e3 * cpu:.2f} ms (system {1e3 * sys_s:.2f}), {faults:.0f} minor faults per frame"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
