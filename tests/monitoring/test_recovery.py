"""Recovery after a fault (issue 6): once a fault is switched off, the next cycle is clean.

One module-wide rig (`cycle_fixtures.start_rig`) with exact preset landings, as in the soak
(tests/soak/test_soak.py): every goto lands on the preset and its frames come from the
renderer's per-pose cache. Each test runs one cycle under one fault kind, switches it off,
and asks the very next cycle not to be a device fault.

On the soak's loaded box (load 15-20 on two cores) the simulator's first full frame of a new
pose took 8-25 s to paint (measured: an 8.4 s gap in a camera's frames after a drift, and over
the readers' 20 s read timeout in a repro). `_LoadedPaint` stands in for that load here: it
slows the painting of every new full frame, which is what made a preset drift outlast itself.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import pytest
from cycle_fixtures import FAST, VIEW, Rig, start_rig

from towerwatch.monitoring.cycle import (
    ActiveCalibration,
    CycleOutcome,
    load_active_calibration,
    run_cycle,
)
from towerwatch.sim.render import Renderer

# The soak's fault-cycle budget: a drift fails its cycle after the move timeout, a dead stream
# after the grab timeout.
PARAMS = replace(FAST, move_timeout_s=3.0, grab_timeout_s=4.0)
# A new pose's first full frame on a loaded box: longer than a drift cycle plus the next
# cycle's presets, so it is still painting when the next cycle grabs.
LOADED_PAINT_S = 8.0


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    r = start_rig(tmp_path_factory.mktemp("recovery"))
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture(scope="module")
def active(rig: Rig) -> ActiveCalibration:
    """Calibrated at the exact preset (the soak's landings), its frames painted and cached."""
    rig.set_landing_sigma(0.0)
    rig.calibrate(seed=5)
    act = load_active_calibration(rig.session_factory, VIEW, rig.data_dir)
    assert act is not None
    return act


class _LoadedPaint:
    """Full frames of poses not yet painted take LOADED_PAINT_S more, as on a loaded box."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        real = Renderer._paint

        def slow(renderer: Renderer, camera: Any, scale: float) -> Any:
            if scale == 1.0:  # drafts (a head in motion) stay cheap
                time.sleep(LOADED_PAINT_S)
            return real(renderer, camera, scale)

        monkeypatch.setattr(Renderer, "_paint", slow)


def _cycle(rig: Rig, active: ActiveCalibration) -> CycleOutcome:
    return run_cycle(rig.context(params=PARAMS), active)


def _codes(out: CycleOutcome) -> list[tuple[str, str | None]]:
    return [(f.code, f.camera) for f in out.faults]


def test_the_rig_runs_clean_cycles(rig: Rig, active: ActiveCalibration) -> None:
    out = _cycle(rig, active)
    assert out.outcome == "clear", out.fault


def test_the_cycle_after_a_preset_drift_is_clean_while_the_drifted_view_still_paints(
    rig: Rig, active: ActiveCalibration, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The stream used to paint the drifted pose on its own thread: for LOADED_PAINT_S the
    # left camera sent nothing, then the drifted picture, though the head was back on its
    # preset. The next cycle was camera_offline (no fresh frame in the grab timeout) or
    # camera_moved (the late drifted picture registered 1.2 deg off).
    _LoadedPaint(monkeypatch)
    left = rig.sim.cameras["left"].faults
    left.update({"preset_drift_deg": (1.2, 0.1)})
    try:
        out = _cycle(rig, active)
    finally:
        left.update({"preset_drift_deg": (0.0, 0.0)})
    assert _codes(out) == [("camera_moved", "left")]
    back = _cycle(rig, active)
    assert back.outcome == "clear", back.fault


def test_the_cycle_after_a_frozen_picture_is_clean(rig: Rig, active: ActiveCalibration) -> None:
    # The reader marks repeated pictures; the first changed one is paired again at once.
    right = rig.sim.cameras["right"].faults
    right.update({"frozen_frame": True})
    try:
        out = _cycle(rig, active)
    finally:
        right.update({"frozen_frame": False})
    assert _codes(out) == [("camera_offline", "right")]
    assert "picture unchanged" in (out.fault or "")
    back = _cycle(rig, active)
    assert back.outcome == "clear", back.fault


def test_the_cycle_after_slow_answers_is_clean(rig: Rig, active: ActiveCalibration) -> None:
    # Slow answers (0.6 s each, within the adapters' 5 s timeouts) only lengthen the cycle;
    # nothing of them is left for the next one (no session dropped, no backoff).
    for side in ("left", "right"):  # ONVIF, ISAPI
        faults = rig.sim.cameras[side].faults
        faults.update({"slow_response_s": 0.6})
        try:
            out = _cycle(rig, active)
        finally:
            faults.update({"slow_response_s": 0.0})
        assert out.outcome == "clear", (side, out.fault)
        back = _cycle(rig, active)
        assert back.outcome == "clear", (side, back.fault)
        assert back.stage_timings_s["ptz"] < out.stage_timings_s["ptz"], side
