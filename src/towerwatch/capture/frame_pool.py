"""`FramePool`: the decode targets an RTSP reader reuses, so that decoding allocates nothing.

A 1920 x 1080 BGR frame is 6.2 MB, and a reader decodes 10 to 25 of them a second. Each one
allocated afresh is carved out of glibc's main arena once its dynamic mmap threshold has
risen (docs/reliability.md, resident memory), and the arena's resident size then drifts with
how frames and the cycle's own allocations interleave. A fixed threshold maps every frame
instead, at 1.14x the CPU per frame (`benchmarks/run_frame_alloc.py`). Decoding into a few
reused arrays avoids both.

A buffer is handed out again only when nothing outside the pool refers to it: no `Frame`,
no view of it, no array exported from it (CPython's reference count says so). A consumer
may keep a frame as long as it likes; the pool then decodes into another buffer, and past
`capacity` it lets OpenCV allocate as before.
"""

from __future__ import annotations

import sys

import numpy as np

# References to a free buffer while `free` looks at it: the pool's list and getrefcount's
# own argument.
_FREE_REFS = 2


class FramePool:
    """Up to `capacity` reusable arrays of one shape and dtype (the stream's frames)."""

    def __init__(self, capacity: int) -> None:
        if capacity < 0:
            raise ValueError(f"capacity must be 0 or more, got {capacity}")
        self.capacity = capacity
        self._buffers: list[np.ndarray] = []
        self.reused = 0  # decodes into a pooled buffer
        self.fresh = 0  # decodes that allocated (first frames, a size change, pool busy)

    def __len__(self) -> int:
        return len(self._buffers)

    def free(self) -> np.ndarray | None:
        """A buffer nobody else holds, or None (then decode into a new array)."""
        for i in range(len(self._buffers)):
            if sys.getrefcount(self._buffers[i]) <= _FREE_REFS:
                return self._buffers[i]
        return None

    def decoded(self, image: np.ndarray, target: np.ndarray | None) -> None:
        """Note what a decode returned: `target` reused, or a new array to keep if there is
        room. A frame of another shape (the stream changed) replaces the pool's buffers."""
        if target is not None and image is target:
            self.reused += 1
            return
        self.fresh += 1
        if self._buffers and (
            self._buffers[0].shape != image.shape or self._buffers[0].dtype != image.dtype
        ):
            self._buffers.clear()  # the old size: held ones live on with their holders
        if len(self._buffers) < self.capacity and image.flags.c_contiguous and image.base is None:
            self._buffers.append(image)
