"""Capture benchmarks: pair skew on loopback, recovery after a dropped stream, MJPEG encode rate.

    .venv/bin/python benchmarks/run_capture.py --grabs 500

Two simulated cameras (`sim.rtsp_server.RtspServer`) and two production readers
(`capture.rtsp_reader.RtspReader`, OpenCV/FFmpeg over RTSP/TCP) run in one process on loopback
with 1920x1080 textured, noisy frames. Prints a Markdown section on stdout; progress on stderr.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import cv2
import numpy as np
from machine import machine

from towerwatch.capture.errors import CaptureError
from towerwatch.capture.pair import PairGrabber
from towerwatch.capture.rtsp_reader import RtspReader, StreamState
from towerwatch.sim.faults import Faults
from towerwatch.sim.rtp_jpeg import encode_jpeg, parse_baseline_jpeg, rtp_payloads
from towerwatch.sim.rtsp_server import RtspServer

W, H = 1920, 1080


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


class SceneLikeSource:
    """Textured ground-like frames with sensor noise (8 noisy variants) and a moving patch."""

    def __init__(self, seed: int, variants: int = 8) -> None:
        rng = np.random.default_rng(seed)
        coarse = rng.integers(0, 256, (H // 16, W // 16, 3), dtype=np.uint8)
        base = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC).astype(np.int16)
        fine = rng.normal(0, 12, (H, W, 1))
        base = np.clip(base + fine, 0, 255)
        self.frames = [
            np.clip(base + rng.normal(0, 2.0, (H, W, 3)), 0, 255).astype(np.uint8)
            for _ in range(variants)
        ]
        self.n = 0

    def __call__(self) -> np.ndarray:
        self.n += 1
        img = self.frames[self.n % len(self.frames)].copy()
        x = (self.n * 16) % (W - 64)
        img[H // 2 : H // 2 + 64, x : x + 64] = 255
        return img


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0..100), nearest rank."""
    s = sorted(values)
    return s[min(len(s) - 1, max(0, int(round(q / 100 * len(s) + 0.5)) - 1))]


def bench_encode(frames: int) -> dict[str, float]:
    """Encode + RFC 2435 packetization of 1920x1080 frames in one thread."""
    source = SceneLikeSource(seed=7)
    images = [source() for _ in range(8)]
    sizes, t0 = [], time.perf_counter()
    for k in range(frames):
        parts = parse_baseline_jpeg(encode_jpeg(images[k % len(images)]))
        rtp_payloads(parts)
        sizes.append(len(parts.scan))
    elapsed = time.perf_counter() - t0
    return {"fps": frames / elapsed, "kb": statistics.mean(sizes) / 1000}


def bench_skew(grabs: int, fps: float, phase_s: float, max_skew_s: float) -> dict[str, object]:
    """Pair skew over `grabs` grabs, each asking for frames captured after the call.

    With a large `max_skew_s` a grab returns the first pair of fresh frames: its skew is the
    streams' natural skew. With the 40 ms limit it measures how often the grabber succeeds.
    """
    servers = [
        RtspServer("127.0.0.1", 0, SceneLikeSource(seed=s), Faults(), fps=fps, phase_s=ph, name=n)
        for s, ph, n in ((1, 0.0, "left"), (2, phase_s, "right"))
    ]
    for s in servers:
        s.start()
    readers = [RtspReader(s.name, s.url).start() for s in servers]
    try:
        for r in readers:
            if not r.wait_state({StreamState.STREAMING}, 20):
                raise RuntimeError(f"{r.name} did not start streaming: {r.health()}")
        grabber = PairGrabber(*readers, max_skew_s=max_skew_s, timeout_s=3.0)
        skews_ms, grab_ms, failures = [], [], {}
        for k in range(grabs):
            t0 = time.monotonic()
            try:
                pair = grabber.grab_pair(after_mono=t0)
            except CaptureError as e:
                failures[type(e).__name__] = failures.get(type(e).__name__, 0) + 1
                continue
            grab_ms.append((time.monotonic() - t0) * 1000)
            skews_ms.append(pair.skew_s * 1000)
            if k % 100 == 99:
                log(f"  {k + 1} grabs, median skew {statistics.median(skews_ms):.1f} ms")
        encode_ms = statistics.mean(1000 * s.encode_s_total / s.frames_encoded for s in servers)
    finally:
        for r in readers:
            r.stop()
        for s in servers:
            s.stop()
    within = sum(1 for s in skews_ms if s <= 40.0)
    return {
        "grabs": grabs,
        "within": within / grabs,
        "median": statistics.median(skews_ms) if skews_ms else float("nan"),
        "p99": percentile(skews_ms, 99) if skews_ms else float("nan"),
        "max": max(skews_ms, default=float("nan")),
        "grab_ms": statistics.median(grab_ms) if grab_ms else float("nan"),
        "failures": failures,
        "encode_ms": encode_ms,
    }


def bench_reconnect(drops_s: list[float]) -> list[dict[str, float]]:
    """Time from the server returning to the reader's next live frame, per drop length."""
    faults = Faults()
    server = RtspServer("127.0.0.1", 0, SceneLikeSource(seed=3), faults, name="left").start()
    reader = RtspReader("left", server.url).start()  # production defaults: backoff 0.5..5 s
    rows = []
    try:
        for drop_s in drops_s:
            if not reader.wait_state({StreamState.STREAMING}, 20):
                raise RuntimeError(f"not streaming before the drop: {reader.health()}")
            failures0 = reader.health().open_failures
            faults.stream_drop = True
            t_drop = time.monotonic()
            reader.wait_state({StreamState.DOWN}, 10)
            t_down = time.monotonic() - t_drop
            time.sleep(max(0.0, drop_s - (time.monotonic() - t_drop)))
            seq = reader.latest().seq
            faults.stream_drop = False
            t_back = time.monotonic()
            frame = reader.wait_frame(seq, 30.0)
            recovered_s = (frame.t_mono if frame else float("nan")) - t_back
            rows.append(
                {
                    "drop_s": drop_s,
                    "down_s": t_down,
                    "attempts": reader.health().open_failures - failures0,
                    "recovered_s": recovered_s,
                }
            )
            log(f"  drop {drop_s:g} s: recovered {recovered_s:.2f} s after the server returned")
    finally:
        reader.stop()
        server.stop()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grabs", type=int, default=500)
    ap.add_argument("--grabs-25fps", type=int, default=200)
    ap.add_argument("--grabs-limited", type=int, default=100)
    ap.add_argument("--drops", default="1,3,10,20", help="drop lengths in s, comma-separated")
    ap.add_argument("--encode-frames", type=int, default=60)
    args = ap.parse_args()
    drops_s = [float(x) for x in args.drops.split(",") if x]

    log("encode ...")
    enc = bench_encode(args.encode_frames)
    log("natural pair skew, frame-locked 10 fps ...")
    locked = bench_skew(args.grabs, 10.0, 0.0, max_skew_s=1.0)
    log("natural pair skew, 25 fps half a frame apart ...")
    offset = bench_skew(args.grabs_25fps, 25.0, 0.020, max_skew_s=1.0)
    log("grabs with the 40 ms limit, 10 fps ...")
    limited = bench_skew(args.grabs_limited, 10.0, 0.0, max_skew_s=0.040)
    log("reconnect ...")
    rec = bench_reconnect(drops_s)

    worst_rec = max(r["recovered_s"] for r in rec)
    out = [
        "## Capture: pair skew and stream recovery (issue 3)",
        "",
        f"Machine: {machine()}. Two simulated cameras and two production readers in one",
        "process on loopback (RTSP/TCP, MJPEG 1920×1080 at q85, textured frames with sensor",
        f"noise, ~{enc['kb']:.0f} kB per frame). Skew = difference of the two frames' arrival",
        "times at the readers. Every grab asks for frames that arrive after the call; the",
        "natural skew is that of the first such pair (no limit), so the share within 40 ms is",
        "not guaranteed by the grabber. The servers tick on a shared grid of the monotonic",
        "clock (frame-locked like clock-synchronized cameras); the 25 fps row shifts one by half",
        "a frame, the worst phase of two free-running 25 fps cameras.",
        "",
        "| Target | Measured | Met |",
        "|---|---|---|",
        f"| Pair skew ≤ 40 ms in ≥ 99 % of grabs | {100 * locked['within']:.1f} % of "
        f"{locked['grabs']} grabs (natural skew: median {locked['median']:.1f} ms, "
        f"p99 {locked['p99']:.1f} ms) | {'yes' if locked['within'] >= 0.99 else 'no'} |",
        f"| Reader recovers ≤ 10 s after the server returns | worst {worst_rec:.1f} s over "
        f"{len(rec)} drops of {', '.join(f'{d:g}' for d in drops_s)} s "
        f"| {'yes' if worst_rec <= 10 else 'no'} |",
        "",
        "| Pair skew | grabs | ≤ 40 ms | median | p99 | max | grab time (median) | failed grabs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, r in (
        ("10 fps, frame-locked (sim default), natural", locked),
        ("25 fps, 20 ms phase offset (free-running worst case), natural", offset),
        ("10 fps, frame-locked, with the 40 ms limit", limited),
    ):
        failed = ", ".join(f"{k} {v}" for k, v in r["failures"].items()) or "0"
        out.append(
            f"| {label} | {r['grabs']} | {100 * r['within']:.1f} % | {r['median']:.1f} ms "
            f"| {r['p99']:.1f} ms | {r['max']:.1f} ms | {r['grab_ms']:.0f} ms | {failed} |"
        )
    out += [
        "",
        "| Drop length | reader `down` after | failed opens during the drop | first live frame "
        "after the server returned |",
        "|---|---|---|---|",
    ]
    for r in rec:
        out.append(
            f"| {r['drop_s']:g} s | {r['down_s']:.2f} s | {r['attempts']} "
            f"| {r['recovered_s']:.2f} s |"
        )
    out += [
        "",
        f"MJPEG encode + RFC 2435 packetization, 1920×1080, one thread: {enc['fps']:.0f} "
        f"frames/s; inside the servers while both stream: {locked['encode_ms']:.1f} ms per "
        "frame (10 fps), including the frame source.",
        "Readers use the defaults: open/read timeouts 5 s, backoff 0.5–5 s with jitter.",
        "",
    ]
    print("\n".join(out))


if __name__ == "__main__":
    main()
