"""The surveillance cycle on PostgreSQL: the same rig as test_cycle.py with its database on the
server (a fresh schema), so alarms, clear counts and device faults are written for real there.

Skips with the reason without a server; fails under TOWERWATCH_REQUIRE_POSTGRES=1 (CI).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
from cycle_fixtures import FAST, VIEW, Rig, start_rig
from sqlalchemy import select

from pg_support import pg_schema, require_postgres
from towerwatch.monitoring.baseline import BaselineDetector
from towerwatch.monitoring.cycle import load_active_calibration, run_cycle
from towerwatch.storage.models import Alarm, Cycle

pytestmark = pytest.mark.postgres


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    require_postgres()
    with pg_schema() as url:
        r = start_rig(Path(tmp_path_factory.mktemp("pgcycle")), database_url=url)
        try:
            r.calibrate(seed=5)
            r.set_landing_sigma(0.0)
            yield r
        finally:
            r.stop()


def _alarms(rig: Rig, kind: str) -> list[Alarm]:
    with rig.session_factory() as s:
        stmt = select(Alarm).where(Alarm.kind == kind).order_by(Alarm.id)
        return list(s.scalars(stmt))


def test_a_crane_alarm_is_raised_updated_and_resolved_on_postgresql(rig: Rig) -> None:
    assert rig.database_url.startswith("postgresql")
    active = load_active_calibration(rig.session_factory, VIEW, rig.data_dir)
    assert active is not None
    ctx = rig.context(detectors=[BaselineDetector()])
    assert run_cycle(ctx, active).outcome == "clear"
    parked = next(o for o in rig.scene.obstacles if o.name == "crane")
    rig.sim.put_obstacle(replace(parked, foot_gcs=(-24.0, 250.0, 0.0)))
    try:
        rig.flush_frames()
        first = run_cycle(ctx, active)
        assert first.outcome == "alarm", first.fault
        second = run_cycle(ctx, active)
        assert set(first.alarms_raised) & set(second.alarms_raised)
    finally:
        rig.sim.put_obstacle(parked)
    rig.flush_frames()
    updated = [a for a in _alarms(rig, "clearance") if a.count >= 2]  # one per crane region
    assert updated and all(a.conductor == "A" and a.active for a in updated)
    for _ in range(FAST.resolve_after_n):
        assert run_cycle(ctx, active).outcome == "clear"
    assert not [a for a in _alarms(rig, "clearance") if a.active]
    with rig.session_factory() as s:
        states = set(s.scalars(select(Cycle.state)))
    assert states == {"done"}


def test_a_dropped_stream_is_a_device_alarm_on_postgresql(rig: Rig) -> None:
    active = load_active_calibration(rig.session_factory, VIEW, rig.data_dir)
    assert active is not None
    ctx = rig.context()
    rig.sim.cameras["right"].faults.update({"stream_drop": True})
    try:
        out = run_cycle(ctx, active)
    finally:
        rig.sim.cameras["right"].faults.update({"stream_drop": False})
    assert out.outcome == "device_fault"
    (device,) = [a for a in _alarms(rig, "device") if a.active]
    assert device.fingerprint == f"{VIEW}:device:camera_offline"
    rig.wait_streaming()
    assert run_cycle(ctx, active).outcome == "clear"
    assert not [a for a in _alarms(rig, "device") if a.active]
