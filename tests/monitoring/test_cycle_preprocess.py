"""Pre-processing in the surveillance cycle: bursts of pairs, anti-shake, averaging, faults.

One module-wide rig (`cycle_fixtures.start_rig`, as tests/monitoring/test_cycle.py): the demo
scene's domes over ONVIF and ISAPI, RTSP readers, a migrated SQLite database, one view
calibrated the way production does; later gotos land exactly on the preset. The grabber is
wrapped (`_Burst`) to count the grabs, keep the raw pairs and, for the sway tests, displace
the frames of a burst as a swaying tower does.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

import cv2
import numpy as np
import pytest
from cycle_fixtures import FAST, VIEW, Rig, start_rig
from sqlalchemy import select

from towerwatch.capture.pair import FramePair, PairGrabber
from towerwatch.config.models import PreprocessConfig
from towerwatch.geometry.camera import Camera, cam_from_gcs, project, rays_gcs
from towerwatch.geometry.conductor import nearest_clearance
from towerwatch.monitoring.cycle import (
    ActiveCalibration,
    CycleOutcome,
    CycleParams,
    Preprocessed,
    Preprocessing,
    ViewContext,
    load_active_calibration,
    preprocessing_of,
    run_cycle,
)
from towerwatch.monitoring.detector import Candidate, DetectionInput
from towerwatch.sim.optics import camera_at
from towerwatch.storage.models import Alarm, Cycle, Measurement
from towerwatch.vision.preprocess import average_frames, register_frame, warp_to_reference

SIDES = ("left", "right")
BURST = 4
# T3 grows under phase C: crown centre (6, 230, 7), radius 3 m (see test_cycle.py).
T3_CENTRE = np.array([6.0, 230.0, 7.0])
# A tower's sway over a burst: a few pixels per frame against the first (cf. benchmarks).
SWAY_PX = ((0.0, 0.0), (2.3, -1.1), (-1.7, 2.2), (1.2, 1.9))


def _params(**table: Any) -> CycleParams:
    return replace(FAST, preprocess=preprocessing_of(PreprocessConfig(**table)))


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    r = start_rig(tmp_path_factory.mktemp("cycle-pre"))
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture(scope="module")
def active(rig: Rig) -> ActiveCalibration:
    cal = rig.calibrate(seed=5)
    rig.set_landing_sigma(0.0)
    act = load_active_calibration(rig.session_factory, VIEW, rig.data_dir)
    assert act is not None and act.id == cal.id
    return act


# ---------------------------------------------------------------- helpers


def _shifted(image: np.ndarray, du: float, dv: float) -> np.ndarray:
    """The picture displaced by (du, dv) pixels (sub-pixel, edges replicated)."""
    if du == 0.0 and dv == 0.0:
        return image
    W = np.array([[1.0, 0.0, du], [0.0, 1.0, dv]])
    h, w = image.shape[:2]
    out = cv2.warpAffine(image, W, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.uint8)


class _Burst:
    """The rig's grabber, counting grabs and keeping the pairs it handed out.

    `sway[side][k]` displaces that camera's k-th frame of the cycle; `after_grab(k)` runs
    after the k-th grab (1-based), e.g. to drop a stream mid-burst.
    """

    def __init__(
        self,
        inner: PairGrabber,
        sway: dict[str, tuple[tuple[float, float], ...]] | None = None,
        after_grab: Callable[[int], None] | None = None,
    ) -> None:
        self.inner, self.left, self.right = inner, inner.left, inner.right
        self.sway = sway or {}
        self.after_grab = after_grab
        self.calls = 0
        self.pairs: list[FramePair] = []  # as grabbed (before any sway)

    def grab_pair(self, after_mono: float | None = None, **kw: Any) -> FramePair:
        self.calls += 1
        pair = self.inner.grab_pair(after_mono, **kw)
        self.pairs.append(pair)
        k = len(self.pairs) - 1
        frames = {}
        for side in SIDES:
            frame = getattr(pair, side)
            if side in self.sway:
                frame = replace(frame, image=_shifted(frame.image, *self.sway[side][k]))
            frames[side] = frame
        if self.after_grab is not None:
            self.after_grab(self.calls)
        return replace(pair, left=frames["left"], right=frames["right"])


class _Seen:
    """A detector that keeps the pair the cycle detects on and reports the given points."""

    name = "seen"

    def __init__(self, candidates: list[Candidate] | None = None) -> None:
        self.candidates = candidates or []
        self.pair: FramePair | None = None

    def detect(self, inp: DetectionInput) -> list[Candidate]:
        self.pair = inp.pair
        return list(self.candidates)


def _context(rig: Rig, grabber: _Burst, params: CycleParams, seen: _Seen) -> ViewContext:
    ctx = rig.context(detectors=[seen], params=params)
    ctx.grabber = grabber  # type: ignore[assignment]
    return ctx


def _true_camera(rig: Rig, side: str = "left") -> Camera:
    spec = rig.scene.left if side == "left" else rig.scene.right
    return camera_at(spec, rig.sim.cameras[side].ptz.position())


def _billboard_point(cam: Camera, uv: tuple[float, float], depth_of: np.ndarray) -> np.ndarray:
    """The GCS point seen at pixel uv at the camera depth of `depth_of` (a tree crown disc)."""
    ray = rays_gcs(cam, [uv])[0]
    z_target = cam_from_gcs(cam, depth_of[None])[0, 2]
    step = z_target / float((cam.R @ ray)[2])
    return cam.center_gcs + step * ray


def _crown_points(rig: Rig) -> list[Candidate]:
    """Nine points on T3's upper crown, left pixels only (the cycle matches them)."""
    cam = _true_camera(rig)
    out = []
    for dx in (-1.0, 0.0, 1.0):
        for dz in (1.5, 2.0, 2.5):
            uv = project(cam, (T3_CENTRE + [dx, 0.0, dz])[None])[0]
            point = (float(uv[0]), float(uv[1]))
            out.append(Candidate(uv_left=point, object_class="tree", source="operator"))
    return out


def _open_alarms(rig: Rig, kind: str) -> list[Alarm]:
    with rig.session_factory() as s:
        stmt = select(Alarm).where(Alarm.kind == kind, Alarm.active.is_(True))
        return list(s.scalars(stmt))


def _stored_preprocess(rig: Rig, cycle_id: int | None) -> dict[str, Any] | None:
    """The cycle row's `preprocess` record, as the database hands it back."""
    assert cycle_id is not None
    with rig.session_factory() as s:
        row = s.get(Cycle, cycle_id)
        assert row is not None
        return row.preprocess


def _as_stored(preprocessed: dict[str, Preprocessed]) -> dict[str, Any]:
    """What the row must hold for the cycle's `preprocessed` (spelled out, not to_record)."""
    return {
        side: {
            "frames": done.frames,
            "used": list(done.used),
            "refused": [{"index": i, "reason": r} for i, r in done.refused],
            "moved": list(done.moved),
            "note": done.note,
        }
        for side, done in preprocessed.items()
    }


def _clear_all(rig: Rig, active: ActiveCalibration) -> None:
    """One single-grab clear cycle resolving whatever the test left open."""
    out = run_cycle(rig.context(params=replace(FAST, resolve_after_n=1)), active)
    assert out.outcome == "clear", out.fault
    assert not _open_alarms(rig, "clearance") and not _open_alarms(rig, "device")


def _patch(image: np.ndarray) -> np.ndarray:
    """A 512 x 512 patch from the middle of a frame (ground, trees and sky), as float."""
    h, w = image.shape[:2]
    return image[h // 2 - 256 : h // 2 + 256, w // 2 - 256 : w // 2 + 256].astype(np.float64)


def _later_frames(
    rig: Rig, last: FramePair, n: int, onto: FramePair
) -> dict[str, list[np.ndarray]]:
    """n more frames per camera after `last`, lined up on `onto`'s pictures.

    Landings are exact, but under load the burst's first frame can still be one encoded a
    moment before the dome came to rest (its arrival, not its capture, is after the settle);
    a sub-pixel offset would read as noise of 10-20 grey levels on the patch's edges."""
    out: dict[str, list[np.ndarray]] = {side: [] for side in SIDES}
    pair = last
    for _ in range(n):
        pair = rig.grabber.grab_pair(max(pair.left.t_mono, pair.right.t_mono) + 1e-3)
        for side in SIDES:
            image = getattr(pair, side).image
            shift = register_frame(getattr(onto, side).image, image)
            assert shift.ok, (side, shift)
            if math.hypot(*shift.shift_px) > 0.05:
                image = warp_to_reference(image, shift)
            out[side].append(image)
    return out


def _temporal_noise(image: np.ndarray, independent: list[np.ndarray]) -> float:
    """Noise of `image` (grey levels): its spread about the mean of frames with noise of their
    own, less their mean's share. (`estimate_noise_sigma` cannot tell here: on the sim's JPEG
    frames its median of integer residuals is one quantum whatever the noise.)"""
    stack = np.stack([_patch(f) for f in independent])
    k = len(independent)
    single_var = float(np.mean(np.var(stack, axis=0, ddof=1)))  # one frame's noise
    spread = float(np.var(_patch(image) - stack.mean(axis=0)))
    return math.sqrt(max(spread - single_var / k, 0.0))


# ---------------------------------------------------------------- configuration to cycle


def test_the_config_table_becomes_the_cycles_preprocessing() -> None:
    off = preprocessing_of(PreprocessConfig())
    assert off == Preprocessing() and not off.enabled and off.frames == 1
    on = preprocessing_of(
        PreprocessConfig(frames=8, anti_shake=False, average="median", defog=True, denoise="nlm")
    )
    assert on.enabled and on.frames == 8
    p = on.params
    assert p.average_frames and not p.anti_shake and p.defog and p.denoise
    assert p.average.method == "median" and p.noise.method == "nlm"
    assert preprocessing_of(PreprocessConfig(denoise="bilateral")).params.noise.method == (
        "bilateral"
    )
    # One frame, de-fogged: still pre-processed (a single frame is de-fogged).
    assert preprocessing_of(PreprocessConfig(defog=True)).enabled


class _NoReader:
    """A frame reader that is never read (the Monitor is only built)."""

    def __init__(self, name: str) -> None:
        self.name = name


def test_the_monitor_gives_each_view_its_own_preprocessing() -> None:
    from pathlib import Path

    from towerwatch.config import load_config
    from towerwatch.monitoring.runtime import Monitor

    demo = Path(__file__).resolve().parents[2] / "configs" / "demo.toml"
    cfg = load_config(demo, env={"TOWERWATCH_VIEWS__0__PREPROCESS__FRAMES": "6"})
    second = cfg.views[0].model_copy(update={"name": "other", "preprocess": PreprocessConfig()})
    cfg = cfg.model_copy(update={"views": [cfg.views[0], second]})
    readers: dict[str, Any] = {side: _NoReader(side) for side in SIDES}
    cameras: dict[str, Any] = {side: object() for side in SIDES}
    # Explicit params elsewhere: the view's table still decides its capture.
    params = replace(FAST, preprocess=Preprocessing(frames=3))
    monitor = Monitor(cfg, None, cameras, readers, params=params)  # type: ignore[arg-type]
    got = {name: state.context.params for name, state in monitor._views.items()}
    assert got["span-ahead"].preprocess == preprocessing_of(cfg.views[0].preprocess)
    assert got["span-ahead"].preprocess.frames == 6
    assert got["other"].preprocess == Preprocessing() and not got["other"].preprocess.enabled
    assert got["other"].settle_s == FAST.settle_s  # the rest of params is kept


# ---------------------------------------------------------------- bursts on the rig


def test_a_burst_of_four_pairs_is_grabbed_in_a_row_and_averages_the_noise_down(
    rig: Rig, active: ActiveCalibration
) -> None:
    grabber, seen = _Burst(rig.grabber), _Seen()
    out = run_cycle(_context(rig, grabber, _params(frames=BURST), seen), active)
    assert out.outcome == "clear", out.fault
    assert grabber.calls == BURST and len(grabber.pairs) == BURST
    later = _later_frames(rig, grabber.pairs[-1], 6, onto=grabber.pairs[0])
    # Each pair was captured after the one before: BURST distinct frames per camera.
    for side in SIDES:
        t = [getattr(p, side).t_mono for p in grabber.pairs]
        seq = [getattr(p, side).seq for p in grabber.pairs]
        assert all(b > a for a, b in zip(t, t[1:], strict=False)), t
        assert len(set(seq)) == BURST
    for before, after in zip(grabber.pairs, grabber.pairs[1:], strict=False):
        assert min(after.left.t_mono, after.right.t_mono) > max(
            before.left.t_mono, before.right.t_mono
        )
    # The pair the detectors saw keeps the first pair's times and numbers, not its pictures.
    first, used = grabber.pairs[0], seen.pair
    assert used is not None
    assert (used.left.seq, used.right.seq, used.skew_s) == (
        first.left.seq,
        first.right.seq,
        first.skew_s,
    )
    with rig.session_factory() as s:
        row = s.get(Cycle, out.cycle_id)
        assert row is not None
        assert row.capture_left_at == first.left.t_utc and row.skew_s == first.skew_s
        assert "preprocess" in (row.stage_timings_s or {})
    assert "preprocess" in out.stage_timings_s
    # The row keeps which frames were averaged: all four of each camera, none refused.
    stored = _stored_preprocess(rig, out.cycle_id)
    assert stored == _as_stored(out.preprocessed) and set(stored) == set(SIDES)
    for side in SIDES:
        assert stored[side]["used"] == list(range(BURST)) and stored[side]["refused"] == []
        assert stored[side]["frames"] == BURST and stored[side]["note"] is None
    for side in SIDES:
        done = out.preprocessed[side]
        assert done.frames == BURST and done.used == tuple(range(BURST)) and done.refused == ()
        raw = getattr(first, side).image
        image = getattr(used, side).image
        assert image.shape == raw.shape and not np.array_equal(image, raw)
        # Noise falls by about sqrt(N) (clipped mean: 1.10 / 2.02 = 0.54 at N = 4 in the
        # benchmark), measured against frames grabbed independently after the cycle and
        # lined up on the burst's first (the one the average is registered to).
        sigma_raw, sigma_out = (_temporal_noise(x, later[side]) for x in (raw, image))
        assert 1.0 < sigma_raw < 3.0, sigma_raw  # the sim's noise 2, after JPEG
        ratio = sigma_out / sigma_raw
        assert 0.4 < ratio < 0.65, (side, sigma_raw, sigma_out)
        # Averaging, not blurring: the average stays on the picture (sub-pixel).
        shift = register_frame(raw, image)
        assert shift.ok and math.hypot(*shift.shift_px) < 0.1, shift


def test_a_swaying_burst_is_stabilised_and_the_crown_still_measures_on_truth(
    rig: Rig, active: ActiveCalibration
) -> None:
    grabber = _Burst(rig.grabber, sway=dict.fromkeys(SIDES, SWAY_PX))
    seen = _Seen(_crown_points(rig))
    out = run_cycle(_context(rig, grabber, _params(frames=BURST), seen), active)
    assert seen.pair is not None and grabber.calls == BURST
    for side in SIDES:
        done = out.preprocessed[side]
        assert done.used == tuple(range(BURST)) and done.refused == ()
        raw = [_shifted(getattr(p, side).image, *SWAY_PX[k]) for k, p in enumerate(grabber.pairs)]
        # The sway is really there: averaged as grabbed, the picture sits at the mean shift.
        mean_sway = np.mean(SWAY_PX, axis=0)
        smeared = register_frame(raw[0], average_frames(raw))
        assert np.allclose(smeared.shift_px, mean_sway, atol=0.3), smeared.shift_px
        # Stabilised, the average keeps the first frame's geometry.
        shift = register_frame(raw[0], getattr(seen.pair, side).image)
        assert shift.ok and math.hypot(*shift.shift_px) < 0.1, shift.shift_px
    # Matched on the processed pair, the crown's points land on the truth (or are refused).
    cam_now = _true_camera(rig)
    assert len(out.measured) + len(out.not_measured) == 9 and len(out.measured) >= 1
    assert all(nm.stage == "match" for nm in out.not_measured)
    for m in out.measured:
        truth = _billboard_point(cam_now, m.uv_left, T3_CENTRE)
        error = np.abs(np.array(m.obj.X_gcs) - truth)
        assert np.all(error <= 3 * np.array(m.sigma_gcs_m) + 0.1), (m.obj.X_gcs, truth)
        true_clearance = nearest_clearance(rig.conductors, truth)
        c = m.obj.clearance
        assert c.conductor == "C"
        assert abs(c.distance_m - true_clearance.distance_m) <= 3 * c.sigma_distance_m + 0.1
    assert out.outcome == "alarm"
    with rig.session_factory() as s:
        rows = list(s.scalars(select(Measurement).where(Measurement.cycle_id == out.cycle_id)))
    assert len(rows) == len(out.measured)
    _clear_all(rig, active)


def _assert_device_fault(out: CycleOutcome, code: str, camera: str) -> None:
    assert out.outcome == "device_fault" and out.measured == ()
    assert [(f.code, f.camera) for f in out.faults] == [(code, camera)]


def test_a_burst_whose_frames_move_beyond_sway_is_camera_moved(
    rig: Rig, active: ActiveCalibration
) -> None:
    # The right picture jumps 60 px after the first frame while the PTZ reports still.
    jump = ((0.0, 0.0), *((60.0, 0.0),) * (BURST - 1))
    grabber, seen = _Burst(rig.grabber, sway={"right": jump}), _Seen()
    out = run_cycle(_context(rig, grabber, _params(frames=BURST), seen), active)
    _assert_device_fault(out, "camera_moved", "right")
    assert "burst" in (out.fault or "") and "moved" in (out.fault or "")
    assert out.preprocessed["right"].used == (0,)
    assert out.preprocessed["right"].moved == tuple(range(1, BURST))
    assert out.preprocessed["left"].used == tuple(range(BURST))
    assert seen.pair is None and "registration" not in out.stage_timings_s
    # The faulted cycle's row still tells which frames were refused, and why.
    stored = _stored_preprocess(rig, out.cycle_id)
    assert stored == _as_stored(out.preprocessed)
    assert stored["right"]["used"] == [0] and stored["right"]["moved"] == list(range(1, BURST))
    assert [r["index"] for r in stored["right"]["refused"]] == list(range(1, BURST))
    assert all(r["reason"] for r in stored["right"]["refused"])
    assert {a.message and "burst" in a.message for a in _open_alarms(rig, "device")} == {True}
    _clear_all(rig, active)


def test_one_frame_jumping_is_left_out_and_the_rest_averaged(
    rig: Rig, active: ActiveCalibration
) -> None:
    jump = ((0.0, 0.0), (0.0, 0.0), (0.0, 60.0), (0.0, 0.0))
    grabber, seen = _Burst(rig.grabber, sway={"left": jump}), _Seen()
    out = run_cycle(_context(rig, grabber, _params(frames=BURST), seen), active)
    assert out.outcome == "clear", out.fault
    left = out.preprocessed["left"]
    assert left.used == (0, 1, 3) and [i for i, _ in left.refused] == [2] and left.moved == (2,)
    assert seen.pair is not None
    stored = _stored_preprocess(rig, out.cycle_id)
    assert stored == _as_stored(out.preprocessed)
    assert stored["left"]["used"] == [0, 1, 3] and stored["left"]["moved"] == [2]
    assert stored["left"]["refused"] == [{"index": 2, "reason": left.refused[0][1]}]
    assert stored["right"]["used"] == list(range(BURST)) and stored["right"]["refused"] == []
    shift = register_frame(grabber.pairs[0].left.image, seen.pair.left.image)
    assert shift.ok and math.hypot(*shift.shift_px) < 0.1


def test_a_stream_dropping_mid_burst_is_camera_offline_as_for_a_single_grab(
    rig: Rig, active: ActiveCalibration
) -> None:
    faults = rig.sim.cameras["right"].faults

    def drop(k: int) -> None:
        if k == 2:
            faults.update({"stream_drop": True})

    grabber, seen = _Burst(rig.grabber, after_grab=drop), _Seen()
    params = replace(_params(frames=BURST), grab_timeout_s=4.0)
    try:
        out = run_cycle(_context(rig, grabber, params, seen), active)
    finally:
        faults.update({"stream_drop": False})
    _assert_device_fault(out, "camera_offline", "right")
    # The third grab failed: nothing after it, no pre-processing, nothing detected.
    assert 3 <= grabber.calls < BURST + 1 and len(grabber.pairs) == grabber.calls - 1
    assert "preprocess" not in out.stage_timings_s and seen.pair is None
    assert out.preprocessed == {}
    assert _stored_preprocess(rig, out.cycle_id) is None  # no record: the burst never ended
    assert {a.message is not None for a in _open_alarms(rig, "device")} == {True}
    rig.wait_streaming()
    _clear_all(rig, active)


def test_a_cycle_without_preprocessing_stores_no_record(
    rig: Rig, active: ActiveCalibration
) -> None:
    grabber, seen = _Burst(rig.grabber), _Seen()
    out = run_cycle(_context(rig, grabber, FAST, seen), active)
    assert out.outcome == "clear", out.fault
    assert grabber.calls == 1 and out.preprocessed == {}
    assert _stored_preprocess(rig, out.cycle_id) is None


class _StopAfterDetection(_Seen):
    """Sets the shutdown event while detecting: the cycle stops before measuring."""

    def __init__(self, shutdown: threading.Event) -> None:
        super().__init__()
        self.shutdown = shutdown

    def detect(self, inp: DetectionInput) -> list[Candidate]:
        self.shutdown.set()
        return super().detect(inp)


def test_a_cycle_interrupted_after_its_burst_keeps_the_record(
    rig: Rig, active: ActiveCalibration
) -> None:
    jump = ((0.0, 0.0), (0.0, 0.0), (0.0, 60.0), (0.0, 0.0))
    shutdown = threading.Event()
    grabber, seen = _Burst(rig.grabber, sway={"left": jump}), _StopAfterDetection(shutdown)
    out = run_cycle(_context(rig, grabber, _params(frames=BURST), seen), active, shutdown=shutdown)
    assert out.outcome == "interrupted" and seen.pair is not None
    assert [i for i, _ in out.preprocessed["left"].refused] == [2]
    stored = _stored_preprocess(rig, out.cycle_id)
    assert stored == _as_stored(out.preprocessed)
    assert stored["left"]["used"] == [0, 1, 3]
