"""A bounded on-disk queue of JSON records, in order: where results wait while the database is away.

Each record is one file `<seq>.json` (seq zero-padded, so names sort in order), written
atomically; a crash leaves either the whole file or none. The queue holds at most
`max_records` records and `max_bytes` bytes. When a new record does not fit, the oldest
records not marked `keep` (alarms are kept) are dropped first; if only kept records remain,
a new kept record is still written (an alarm is never dropped) and a new unkept one is not.
Dropped records are counted, and logged.

Files that cannot be read back (a disk fault, a hand edit) are moved to `rejected/` with the
reason logged, never deleted.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from towerwatch.fileio import write_atomic

logger = logging.getLogger(__name__)

_SUFFIX = ".json"
_KEEP = "keep"  # file-name marker of a record that is never dropped


@dataclass(frozen=True)
class SpoolStats:
    """What `/status` and `/metrics` show of the queue."""

    records: int
    bytes: int
    oldest_age_s: float | None  # None when empty
    dropped_total: int  # since the process started
    rejected_total: int  # unreadable files moved aside, since the process started


@dataclass(frozen=True)
class SpoolItem:
    """One queued record: its file, its JSON body, whether it must never be dropped."""

    path: Path
    body: dict[str, Any]
    keep: bool


class Spool:
    """The queue under `directory` (created on first write)."""

    def __init__(
        self, directory: Path, max_records: int = 10_000, max_bytes: int = 200 * 1024 * 1024
    ) -> None:
        if max_records < 1 or max_bytes < 1:
            raise ValueError("max_records and max_bytes must be positive")
        self.directory = Path(directory)
        self.max_records = max_records
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._dropped = 0
        self._rejected = 0
        self._seq = self._last_seq()

    def _files(self) -> list[Path]:
        if not self.directory.is_dir():
            return []
        return sorted(p for p in self.directory.iterdir() if p.suffix == _SUFFIX and p.is_file())

    def _last_seq(self) -> int:
        files = self._files()
        return int(files[-1].name.split(".", 1)[0]) if files else 0

    def __len__(self) -> int:
        return len(self._files())

    def append(self, body: dict[str, Any], *, keep: bool) -> bool:
        """Queue a record; False when it was not queued (full of kept records, and not kept)."""
        data = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
        with self._lock:
            files = self._files()
            sizes = {p: p.stat().st_size for p in files}
            droppable = [p for p in files if f".{_KEEP}." not in p.name]
            while droppable and (
                len(sizes) + 1 > self.max_records
                or sum(sizes.values()) + len(data) > self.max_bytes
            ):
                victim = droppable.pop(0)
                victim.unlink(missing_ok=True)
                sizes.pop(victim, None)
                self._dropped += 1
                logger.warning("spool full: dropped the oldest non-alarm record %s", victim.name)
            full = (
                len(sizes) + 1 > self.max_records
                or sum(sizes.values()) + len(data) > self.max_bytes
            )
            if full and not keep:
                self._dropped += 1
                logger.warning("spool full of alarm records: a non-alarm record was dropped")
                return False
            if full:
                logger.error("spool over its bound: an alarm record is kept anyway")
            self._seq += 1
            name = f"{self._seq:012d}.{_KEEP}{_SUFFIX}" if keep else f"{self._seq:012d}{_SUFFIX}"
            self.directory.mkdir(parents=True, exist_ok=True)
            write_atomic(self.directory / name, data)
            return True

    def items(self) -> Iterator[SpoolItem]:
        """The queued records, oldest first; unreadable files are moved to rejected/."""
        for path in self._files():
            try:
                body = json.loads(path.read_bytes())
                if not isinstance(body, dict):
                    raise ValueError("not a JSON object")
            except FileNotFoundError:
                continue
            except (OSError, ValueError) as exc:
                self.reject(path, f"unreadable: {exc}")
                continue
            yield SpoolItem(path, body, f".{_KEEP}." in path.name)

    def remove(self, item: SpoolItem) -> None:
        """Forget a record once it is stored."""
        item.path.unlink(missing_ok=True)

    def reject(self, path: Path, reason: str) -> None:
        """Move a record that cannot be applied to rejected/ (kept for staff, not retried)."""
        target = self.directory / "rejected" / path.name
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
        except OSError as exc:
            logger.error("spool: %s could not be moved aside: %s", path.name, exc)
            return
        with self._lock:
            self._rejected += 1
        logger.error("spool: record %s moved to rejected/: %s", path.name, reason)

    def stats(self) -> SpoolStats:
        """Records, bytes, age of the oldest, drops and rejections."""
        files = self._files()
        total, oldest = 0, None
        for p in files:
            try:
                st = p.stat()
            except FileNotFoundError:
                continue
            total += st.st_size
            oldest = st.st_mtime if oldest is None else min(oldest, st.st_mtime)
        age = None if oldest is None else max(0.0, time.time() - oldest)
        return SpoolStats(len(files), total, age, self._dropped, self._rejected)
