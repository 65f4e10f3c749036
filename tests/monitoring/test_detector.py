"""Detector interface and the bounded, thread-safe FlaggedPoints queue."""

from __future__ import annotations

import threading
from typing import Any

import pytest

from towerwatch.monitoring.detector import Candidate, Detector, FlaggedPoints, FlagQueueFull

INP: Any = None  # FlaggedPoints ignores the detection input


def test_candidate_point_or_box() -> None:
    assert Candidate(uv_left=(3.0, 4.0)).top_uv_left == (3.0, 4.0)
    assert Candidate(box_left=(10.0, 20.0, 30.0, 80.0)).top_uv_left == (20.0, 20.0)
    with pytest.raises(ValueError, match="exactly one"):
        Candidate()
    with pytest.raises(ValueError, match="exactly one"):
        Candidate(uv_left=(1.0, 1.0), box_left=(0.0, 0.0, 2.0, 2.0))
    with pytest.raises(ValueError, match="u0 < u1"):
        Candidate(box_left=(30.0, 20.0, 10.0, 80.0))
    with pytest.raises(ValueError, match="finite"):
        Candidate(uv_left=(float("nan"), 1.0))


def test_flagged_points_is_a_detector_and_drains() -> None:
    fp = FlaggedPoints("span12", max_pending=3)
    assert isinstance(fp, Detector)
    a, b = Candidate(uv_left=(1.0, 2.0), source="operator"), Candidate(uv_left=(5.0, 6.0))
    fp.flag(a)
    fp.flag(b)
    assert fp.pending == 2
    assert fp.detect(INP) == [a, b]
    assert fp.detect(INP) == []


def test_flagged_points_bounded() -> None:
    fp = FlaggedPoints("v", max_pending=2)
    fp.flag(Candidate(uv_left=(1.0, 1.0)))
    fp.flag(Candidate(uv_left=(2.0, 2.0)))
    with pytest.raises(FlagQueueFull, match="v"):
        fp.flag(Candidate(uv_left=(3.0, 3.0)))
    assert fp.pending == 2
    with pytest.raises(ValueError):
        FlaggedPoints("v", max_pending=0)


def test_flagged_points_thread_safe() -> None:
    fp = FlaggedPoints("v", max_pending=10_000)
    taken: list[Candidate] = []
    lock = threading.Lock()

    def producer(k: int) -> None:
        for i in range(500):
            fp.flag(Candidate(uv_left=(float(k), float(i))))

    def consumer() -> None:
        for _ in range(200):
            got = fp.detect(INP)
            with lock:
                taken.extend(got)

    threads = [threading.Thread(target=producer, args=(k,)) for k in range(4)]
    threads.append(threading.Thread(target=consumer))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    taken.extend(fp.detect(INP))
    assert len(taken) == 2000
    assert len({c.uv_left for c in taken}) == 2000
