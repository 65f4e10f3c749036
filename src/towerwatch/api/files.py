"""Files the API serves from the tower's data directory, confined to it.

Rows store paths relative to data_dir (snapshots, reference frames). A row is data, not a
trusted path: an absolute path, a ``..`` part or a symlink leading out of data_dir is refused
(logged as a warning) exactly like a missing file, so the API never reads outside data_dir.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from fastapi import Response

from towerwatch.storage.retention import PathEscape, resolve_data_path

logger = logging.getLogger(__name__)

MAX_SERVED_BYTES = 64 * 1024 * 1024
JPEG_RESPONSE: dict[int | str, dict[str, Any]] = {
    200: {"content": {"image/jpeg": {}}, "description": "the annotated left image"}
}


def confined_path(data_dir: Path, relative: str, what: str) -> Path | None:
    """The existing regular file data_dir/relative if it stays inside data_dir, else None.

    >>> confined_path(Path("/nonexistent"), "../etc/passwd", "snapshot") is None
    True
    """
    try:
        resolved = resolve_data_path(data_dir, relative)
    except PathEscape as exc:
        logger.warning("%s refused: %s", what, exc)
        return None
    except (OSError, RuntimeError):  # unreadable, or a symlink loop
        return None
    if not resolved.is_file():
        return None
    return resolved


def read_confined(data_dir: Path | None, relative: str | None, what: str) -> bytes | None:
    """The bytes of a file stored under data_dir, or None when absent or refused."""
    if data_dir is None or relative is None:
        return None
    path = confined_path(data_dir, relative, what)
    if path is None:
        return None
    try:
        with path.open("rb") as fh:
            data = fh.read(MAX_SERVED_BYTES + 1)
    except OSError as exc:
        logger.warning("%s %s unreadable: %s", what, path, exc.strerror)
        return None
    if len(data) > MAX_SERVED_BYTES:
        logger.warning("%s %s larger than %d bytes: not served", what, path, MAX_SERVED_BYTES)
        return None
    return data


def jpeg_response(image: bytes) -> Response:
    """A JPEG answer that browsers must not sniff as anything else."""
    return Response(image, media_type="image/jpeg", headers={"X-Content-Type-Options": "nosniff"})
