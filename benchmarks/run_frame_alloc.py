"""What decoded frames cost in CPU and page faults: into new arrays, as the RTSP readers did,
or into their pool of reused arrays (`capture.frame_pool`). Run it with and without
`MALLOC_MMAP_THRESHOLD_=1048576` and compare (docs/reliability.md, resident memory).

    .venv/bin/python benchmarks/run_frame_alloc.py [--frames 300]

Writes a 1920 x 1080 MJPEG file (quality 85, 30 textured frames) and decodes it again and
again through OpenCV's FFmpeg backend, as the readers do, keeping the last three frames
alive and taking each one's picture checksum, as the readers do. Prints wall and CPU time per
frame and the minor page faults per frame, for both ways in one run. With the threshold
fixed, every new array's pages are faulted in afresh; the pool faults in none.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from machine import machine  # noqa: E402

from towerwatch.capture.frame_pool import FramePool  # noqa: E402
from towerwatch.capture.rtsp_reader import POOL_FRAMES, picture_checksum  # noqa: E402

_WARMUP = 20
_KEPT = 3  # frames alive at once: the readers' latest, the one in decode, the cycle's
_CLIP_FRAMES = 30


def _clip(path: Path) -> None:
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8), (5, 5), 2)
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (1920, 1080))
    if not out.isOpened():
        raise SystemExit("could not write the test clip (OpenCV without an MJPEG writer?)")
    for i in range(_CLIP_FRAMES):
        out.write(np.roll(base, 8 * i, axis=1))
    out.release()


def _run(path: Path, frames: int, pooled: bool) -> tuple[float, float, float, float]:
    """(wall, CPU, system CPU) seconds and minor faults, per frame."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    pool = FramePool(POOL_FRAMES if pooled else 0)
    kept: list[np.ndarray] = []

    def one() -> None:
        nonlocal kept
        target = pool.free()
        ok, image = cap.read(target) if target is not None else cap.read()
        if not ok:  # the clip's end: from the start again
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = cap.read(target) if target is not None else cap.read()
            if not ok:
                raise SystemExit("could not decode the test clip")
        pool.decoded(image, target)
        picture_checksum(image)
        kept = [*kept, image][-_KEPT:]

    for _ in range(_WARMUP):
        one()
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(frames):
        one()
    wall = (time.perf_counter() - t0) / frames
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cap.release()
    cpu = (r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime) / frames
    return wall, cpu, (r1.ru_stime - r0.ru_stime) / frames, (r1.ru_minflt - r0.ru_minflt) / frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    if args.frames < 1:
        ap.error("--frames must be at least 1")
    threshold = os.environ.get("MALLOC_MMAP_THRESHOLD_", "dynamic")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "clip.avi"
        _clip(path)
        results = {way: _run(path, args.frames, way == "pool") for way in ("new arrays", "pool")}
    print(f"{machine()}; MALLOC_MMAP_THRESHOLD_ {threshold}, {args.frames} frames each way:")
    for way, (wall, cpu, sys_s, faults) in results.items():
        print(
            f"- {way}: {1e3 * wall:.2f} ms per frame, CPU {1e3 * cpu:.2f} ms "
            f"(system {1e3 * sys_s:.2f}), {faults:.0f} minor faults per frame"
        )
    ratio = results["new arrays"][1] / results["pool"][1]
    print(f"- CPU per frame, new arrays over pool: {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
