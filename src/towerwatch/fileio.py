"""File helpers for the command line: JSON reading with clear errors, atomic writes."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from towerwatch.geometry.errors import InputError


def read_json(path: str | Path, what: str) -> Any:
    """Parse a JSON file; InputError names the file and the problem."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InputError(f"{what} file not found: {p}") from None
    except OSError as exc:
        raise InputError(f"cannot read {what} file {p}: {exc.strerror}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{what} file {p} is not valid JSON: {exc.msg} at line {exc.lineno}"
        ) from None


def write_atomic(path: str | Path, data: bytes | str) -> None:
    """Write a file so that readers see the old content or the whole new one, never a part."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(raw)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write JSON (indented, trailing newline) atomically."""
    write_atomic(path, json.dumps(obj, indent=2) + "\n")
