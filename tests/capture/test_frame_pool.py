"""The reader's decode targets: reused only when nobody holds them, never past capacity."""

from __future__ import annotations

import numpy as np
import pytest

from towerwatch.capture.frame_pool import FramePool


def _decode(pool: FramePool, shape: tuple[int, ...] = (4, 6, 3)) -> np.ndarray:
    """What RtspReader does per frame: into a free buffer if any, else a new array (as
    cv2.VideoCapture.read does when the target has another size)."""
    target = pool.free()
    fits = target is not None and target.shape == shape
    image = target if fits else np.zeros(shape, np.uint8)
    pool.decoded(image, target)
    return image


def test_a_buffer_is_reused_only_once_nobody_holds_it() -> None:
    pool = FramePool(2)
    a = _decode(pool)
    b = _decode(pool)
    assert a is not b and len(pool) == 2 and pool.fresh == 2
    held_view = a[1:, :]  # a view keeps its base alive: still held
    del a
    c = _decode(pool)  # both held (b, and a through its view): a third array, not pooled
    assert c is not b and c.base is None and len(pool) == 2
    assert not np.shares_memory(c, held_view)
    del held_view
    d = _decode(pool)
    assert pool.reused == 1 and not np.shares_memory(d, b)
    assert d.shape == (4, 6, 3)


def test_a_new_frame_size_replaces_the_buffers_and_holders_keep_theirs() -> None:
    pool = FramePool(3)
    old = _decode(pool)
    old[:] = 7
    _decode(pool)  # a second buffer, free at once
    assert len(pool) == 2
    bigger = _decode(pool, (8, 6, 3))  # the stream changed size
    assert len(pool) == 1 and pool.free() is None  # only the new one, and `bigger` holds it
    del bigger
    target = pool.free()
    assert target is not None and target.shape == (8, 6, 3)
    assert int(old.max()) == 7  # a holder of the old size keeps its picture


def test_capacity_zero_never_keeps_a_buffer_and_negative_is_refused() -> None:
    pool = FramePool(0)
    _decode(pool)
    assert len(pool) == 0 and pool.free() is None
    with pytest.raises(ValueError, match="capacity"):
        FramePool(-1)
