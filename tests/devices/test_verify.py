"""Preset verification with a scripted fake camera and a fake clock (no real waiting)."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from towerwatch.devices.base import PTZPosition, PTZStatus
from towerwatch.devices.errors import DeviceTimeout, PresetFault
from towerwatch.devices.verify import PresetNotReached, pose_error_deg, wait_for_preset

TARGET = PTZPosition(30.0, 15.0, 3.0)


class FakeClock:
    """Monotonic time that only moves when someone sleeps."""

    def __init__(self) -> None:
        self.now_s = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now_s

    def sleep(self, dt_s: float) -> None:
        assert dt_s >= 0.0
        self.sleeps.append(dt_s)
        self.now_s += dt_s


class FakeCamera:
    """A dome whose reported pose (and MoveStatus) follow a script of time."""

    name = "left"

    def __init__(
        self,
        clock: FakeClock,
        pose_at: Callable[[float], PTZPosition],
        moving_at: Callable[[float], bool | None] = lambda _t: None,
    ) -> None:
        self.clock = clock
        self.pose_at = pose_at
        self.moving_at = moving_at
        self.polls = 0

    def status(self) -> PTZStatus:
        self.polls += 1
        t = self.clock()
        return PTZStatus(self.pose_at(t), self.moving_at(t))


def slew(start: PTZPosition, end: PTZPosition, duration_s: float) -> Callable[[float], PTZPosition]:
    """Linear move from start to end over duration_s, then still (no pan wrap)."""

    def pose(t: float) -> PTZPosition:
        f = min(1.0, t / duration_s)
        return PTZPosition(
            start.pan_deg + f * (end.pan_deg - start.pan_deg),
            start.tilt_deg + f * (end.tilt_deg - start.tilt_deg),
            start.zoom + f * (end.zoom - start.zoom),
        )

    return pose


def run(cam: FakeCamera, clock: FakeClock, **kwargs: float) -> PTZStatus:
    kwargs.setdefault("timeout_s", 10.0)
    return wait_for_preset(
        cam, TARGET, settle_s=0.5, poll_s=0.1, clock=clock, sleep=clock.sleep, **kwargs
    )


def test_returns_once_settled_within_tolerance() -> None:
    clock = FakeClock()
    landing = PTZPosition(30.05, 14.97, 3.0)
    cam = FakeCamera(clock, slew(PTZPosition(0.0, 0.0, 1.0), landing, 2.0))
    st = run(cam, clock)
    assert st.position == landing
    assert 2.5 - 1e-9 <= clock.now_s <= 2.7  # stopped at 2.0, then still for settle_s
    assert max(clock.sleeps) <= 0.1 + 1e-12


def test_passing_through_the_target_is_not_arriving() -> None:
    clock = FakeClock()
    far = PTZPosition(60.0, 15.0, 3.0)  # the path crosses TARGET at t = 1 s
    cam = FakeCamera(clock, slew(PTZPosition(0.0, 15.0, 3.0), far, 2.0))
    with pytest.raises(PresetNotReached) as e:
        run(cam, clock, timeout_s=5.0)
    assert e.value.settled and e.value.distance_deg == pytest.approx(30.0)


def test_settling_outside_tolerance_is_a_preset_fault() -> None:
    clock = FakeClock()
    drifted = PTZPosition(30.5, 15.0, 3.0)  # e.g. injected preset drift
    cam = FakeCamera(clock, slew(PTZPosition(0.0, 0.0, 1.0), drifted, 1.0))
    with pytest.raises(PresetFault) as e:
        run(cam, clock, tolerance_deg=0.2, timeout_s=4.0)
    err = e.value
    assert isinstance(err, PresetNotReached) and err.camera == "left"
    assert err.settled and err.last_position == drifted
    assert err.distance_deg == pytest.approx(0.5)
    assert clock.now_s == pytest.approx(4.0)  # waited the whole timeout, not longer
    assert "left" in str(err) and "0.500°" in str(err) and "30.50" in str(err)


def test_never_stopping_is_a_preset_fault_that_says_so() -> None:
    clock = FakeClock()
    cam = FakeCamera(clock, lambda t: PTZPosition(30.0 + 0.3 * t, 15.0, 3.0))  # slow creep
    with pytest.raises(PresetNotReached, match="still moving") as e:
        run(cam, clock, timeout_s=3.0)
    assert not e.value.settled


def test_move_status_stuck_idle_is_ignored() -> None:
    clock = FakeClock()
    cam = FakeCamera(clock, slew(PTZPosition(0.0, 0.0, 1.0), TARGET, 3.0), lambda _t: False)
    run(cam, clock)
    assert clock.now_s >= 3.5 - 1e-9  # waited for the real stop despite "idle" all along


def test_move_status_stuck_moving_is_ignored() -> None:
    clock = FakeClock()
    cam = FakeCamera(clock, slew(PTZPosition(0.0, 0.0, 1.0), TARGET, 1.0), lambda _t: True)
    assert run(cam, clock).moving is True
    assert clock.now_s <= 1.7


def test_reporting_flicker_of_one_step_still_counts_as_settled() -> None:
    clock = FakeClock()
    cam = FakeCamera(clock, lambda t: PTZPosition(30.0 + (0.1 if int(t * 10) % 2 else 0.0), 15, 3))
    run(cam, clock)
    assert clock.now_s <= 0.7


def test_pan_wraps_around_north() -> None:
    clock = FakeClock()
    expected = PTZPosition(359.95, 15.0, 3.0)
    cam = FakeCamera(clock, lambda _t: PTZPosition(0.05, 15.0, 3.0))
    st = wait_for_preset(cam, expected, clock=clock, sleep=clock.sleep, settle_s=0.2, poll_s=0.1)
    assert pose_error_deg(st.position, expected) == pytest.approx(0.1)


def test_wrong_zoom_is_a_preset_fault() -> None:
    clock = FakeClock()
    cam = FakeCamera(clock, lambda _t: PTZPosition(30.0, 15.0, 4.0))
    with pytest.raises(PresetNotReached, match="zoom off by 1.00") as e:
        run(cam, clock, timeout_s=2.0)
    assert e.value.distance_deg == 0.0 and e.value.zoom_error == pytest.approx(1.0)


def test_needs_two_polls_even_with_no_settle_time() -> None:
    clock = FakeClock()
    cam = FakeCamera(clock, lambda _t: TARGET)
    wait_for_preset(cam, TARGET, settle_s=0.0, poll_s=0.1, clock=clock, sleep=clock.sleep)
    assert cam.polls == 2


def test_device_errors_while_polling_propagate() -> None:
    clock = FakeClock()

    class Broken(FakeCamera):
        def status(self) -> PTZStatus:
            raise DeviceTimeout("left", "no answer within 0.2 s")

    with pytest.raises(DeviceTimeout):
        run(Broken(clock, lambda _t: TARGET), clock)


def test_zero_timeout_polls_once_and_reports() -> None:
    clock = FakeClock()
    cam = FakeCamera(clock, lambda _t: PTZPosition(0.0, 0.0, 1.0))
    with pytest.raises(PresetNotReached):
        run(cam, clock, timeout_s=0.0)
    assert cam.polls == 1 and clock.now_s == 0.0
