"""The alarm snapshot, drawn like the paper's Fig. 17, and its atomic write under data_dir.

On the left image of the capture, with the drift-corrected left camera: every conductor as a
projected polyline, each alarming object's top point (red circle), the nearest conductor point
(blue circle), a line between them labelled with the clearance and its 1-sigma in metres, and
an upper-left panel with the view, the capture time (UTC) and both points' GCS coordinates.

Snapshots live at `data_dir/snapshots/<view>/<YYYY-MM-DD>/cycle-<id>.jpg` (UTC date); the
path stored in the database is relative to data_dir so the directory can move.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.fileio import write_atomic
from towerwatch.geometry.camera import Camera, depth_m, project
from towerwatch.geometry.conductor import Catenary, clearance_to
from towerwatch.monitoring.rules import Decision

logger = logging.getLogger(__name__)

SNAPSHOT_DIR = "snapshots"
JPEG_QUALITY = 90
CONDUCTOR_SAMPLES = 400  # per span: smooth enough at f ~ 5000 px and 400 m

# BGR colours
_RED = (40, 40, 230)  # top point of the object (Fig. 17's red circle)
_BLUE = (230, 120, 30)  # nearest conductor point (Fig. 17's blue circle)
_LINE = (0, 215, 255)  # clearance segment
_CONDUCTOR = (255, 255, 255)
_SEVERITY_BGR = {"critical": (40, 40, 230), "warning": (0, 165, 255), "notice": (0, 215, 255)}
_PANEL = (20, 20, 20)
_TEXT = (245, 245, 245)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_MAX_PX = 1e5  # pixel coordinates are clamped before drawing (cv2 wants int32)


class SnapshotError(RuntimeError):
    """The annotated image could not be encoded (the file write raises OSError instead)."""


def _pixels(camera: Camera, X_gcs: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Pixels (N, 2) of points in front of the camera; None when any is behind it."""
    if np.any(depth_m(camera, X_gcs) <= 0.1):
        return None
    return np.clip(project(camera, X_gcs), -_MAX_PX, _MAX_PX)


def _pt(uv: NDArray[np.float64]) -> tuple[int, int]:
    return (round(float(uv[0])), round(float(uv[1])))


def _scale(image: NDArray[np.uint8]) -> float:
    """Text and line scale: 1.0 at 1080 lines."""
    return max(float(image.shape[0]) / 1080.0, 0.35)


def _draw_conductors(
    img: NDArray[np.uint8], camera: Camera, conductors: Iterable[Catenary], s: float
) -> None:
    for cat in conductors:
        X = cat.sample(CONDUCTOR_SAMPLES)
        front = depth_m(camera, X) > 0.1
        # Draw each run of points in front of the camera as one polyline.
        runs = np.split(np.arange(len(X)), np.flatnonzero(np.diff(front.astype(np.int8))) + 1)
        for run in runs:
            if len(run) < 2 or not front[run[0]]:
                continue
            uv = np.clip(project(camera, X[run]), -_MAX_PX, _MAX_PX)
            pts = np.round(uv).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, _CONDUCTOR, max(1, round(2 * s)), cv2.LINE_AA)
        end = _pixels(camera, cat.point_at(cat.span_m * 0.5)[None])
        if end is not None:
            u, v = _pt(end[0])
            cv2.putText(img, cat.name, (u + 6, v - 6), _FONT, 0.6 * s, _CONDUCTOR, 1, cv2.LINE_AA)


def _text_block(
    img: NDArray[np.uint8], lines: Sequence[str], s: float, avoid: Sequence[tuple[int, int]]
) -> None:
    """Lines of text on a dark panel: upper left like Fig. 17, unless it would hide a point
    in `avoid`; then the first other corner that does not."""
    scale, thick = 0.7 * s, max(1, round(1.4 * s))
    sizes = [cv2.getTextSize(t, _FONT, scale, thick)[0] for t in lines]
    line_h = max(h for _, h in sizes) + round(12 * s)
    width = min(max(w for w, _ in sizes) + round(20 * s), img.shape[1])
    height = min(line_h * len(lines) + round(12 * s), img.shape[0])
    m = round(10 * s)
    H, W = img.shape[:2]
    corners = [(m, m), (m, H - height - m), (W - width - m, m), (W - width - m, H - height - m)]
    pad = round(20 * s)

    def hides(x0: int, y0: int) -> bool:
        return any(
            x0 - pad <= u <= x0 + width + pad and y0 - pad <= v <= y0 + height + pad
            for u, v in avoid
        )

    x0, y0 = next((c for c in corners if not hides(*c)), corners[0])
    x0, y0 = max(x0, 0), max(y0, 0)
    roi = img[y0 : y0 + height, x0 : x0 + width]
    panel = np.full_like(roi, _PANEL)
    cv2.addWeighted(panel, 0.65, roi, 0.35, 0.0, dst=roi)
    for k, text in enumerate(lines):
        org = (x0 + round(10 * s), y0 + line_h * (k + 1))
        cv2.putText(img, text, org, _FONT, scale, _TEXT, thick, cv2.LINE_AA)


Rect = tuple[int, int, int, int]  # x0, y0, x1, y1


def _label(
    img: NDArray[np.uint8],
    text: str,
    org: tuple[int, int],
    colour: tuple[int, int, int],
    s: float,
    placed: list[Rect],
) -> None:
    """Text with a dark outline (readable on sky and ground), moved down until it does not
    cover a label already `placed` (two alarms of one object sit close together)."""
    scale, thick = 0.8 * s, max(1, round(2 * s))
    (w, h), base = cv2.getTextSize(text, _FONT, scale, thick + 3)
    x, y = org
    for _ in range(len(placed) + 1):
        rect = (x, y - h, x + w, y + base)
        if not any(
            r[0] < rect[2] and rect[0] < r[2] and r[1] < rect[3] and rect[1] < r[3] for r in placed
        ):
            break
        y += h + base + round(4 * s)
    placed.append((x, y - h, x + w, y + base))
    cv2.putText(img, text, (x, y), _FONT, scale, (0, 0, 0), thick + 3, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), _FONT, scale, colour, thick, cv2.LINE_AA)


def _fmt_xyz(X: Sequence[float]) -> str:
    return f"({X[0]:.1f}, {X[1]:.1f}, {X[2]:.1f})"


def annotate_fig17(
    left_bgr: NDArray[np.uint8],
    camera_left: Camera,
    decisions: Sequence[Decision],
    conductors: Sequence[Catenary],
    *,
    view: str = "",
    at: datetime | None = None,
) -> NDArray[np.uint8]:
    """A copy of the left image (BGR) annotated like Fig. 17 with each decision's clearance.

    `camera_left` maps GCS to the pixels of `left_bgr` (the drift-corrected camera); the
    nearest conductor point is recomputed from the decision's position and conductor name.
    """
    if left_bgr.ndim != 3 or left_bgr.shape[2] != 3 or left_bgr.dtype != np.uint8:
        raise ValueError(f"left_bgr must be an (H, W, 3) uint8 image, got {left_bgr.shape}")
    img = np.ascontiguousarray(left_bgr).copy()
    s = _scale(img)
    _draw_conductors(img, camera_left, conductors, s)
    by_name = {c.name: c for c in conductors}
    stamp = (at or datetime.now(UTC)).astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    panel = [f"view {view or (decisions[0].view if decisions else '?')}  {stamp}"]
    radius, thick = max(4, round(14 * s)), max(1, round(2 * s))
    marks: list[tuple[int, int]] = []
    labels: list[Rect] = []
    for k, d in enumerate(decisions, start=1):
        top = np.asarray(d.position_gcs, dtype=np.float64)
        cat = by_name.get(d.conductor)
        near = clearance_to(cat, top).nearest_gcs if cat is not None else None
        uv_top = _pixels(camera_left, top[None])
        uv_near = _pixels(camera_left, near[None]) if near is not None else None
        marks += [_pt(uv[0]) for uv in (uv_top, uv_near) if uv is not None]
        colour = _SEVERITY_BGR.get(d.severity or "", _LINE)
        label = f"#{k} {d.clearance_m:.2f} +/- {d.sigma_clearance_m:.2f} m"
        if uv_top is not None and uv_near is not None:
            cv2.line(img, _pt(uv_top[0]), _pt(uv_near[0]), _LINE, thick, cv2.LINE_AA)
            mid = 0.5 * (uv_top[0] + uv_near[0])
            _label(img, label, _pt(mid + 12 * s), colour, s, labels)
        if uv_near is not None:
            cv2.circle(img, _pt(uv_near[0]), radius, _BLUE, thick, cv2.LINE_AA)
        if uv_top is not None:
            cv2.circle(img, _pt(uv_top[0]), radius, _RED, thick, cv2.LINE_AA)
            if uv_near is None:
                org = _pt(uv_top[0] + np.array([radius + 4, -radius]))
                _label(img, label, org, colour, s, labels)
        panel.append(
            f"#{k} {d.severity} {d.object_class}: clearance {d.clearance_m:.2f} m "
            f"(1-sigma {d.sigma_clearance_m:.2f}) to {d.conductor}, height {d.height_m:.1f} m"
        )
        near_text = _fmt_xyz(near.tolist()) if near is not None else "?"
        panel.append(f"   top {_fmt_xyz(d.position_gcs)}  conductor {near_text}  GCS m")
    _text_block(img, panel, s, marks)
    return img


def snapshot_relpath(view: str, cycle_id: int | str, at: datetime) -> Path:
    """The snapshot's path relative to data_dir (UTC date of `at`); a cycle without a row yet
    (its results queued while the database is away) is named by its report uid.

    >>> str(snapshot_relpath("span12", 7, datetime(2026, 5, 1, 23, 30, tzinfo=UTC)))
    'snapshots/span12/2026-05-01/cycle-7.jpg'
    """
    if not view or "/" in view or view in (".", ".."):
        raise ValueError(f"view name {view!r} cannot be a directory name")
    day = at.astimezone(UTC).strftime("%Y-%m-%d")
    name = str(int(cycle_id)) if isinstance(cycle_id, int) else str(cycle_id)
    if not re.fullmatch(r"[0-9A-Za-z-]{1,64}", name):
        raise ValueError(f"cycle name {name!r} cannot be a file name")
    return Path(SNAPSHOT_DIR) / view / day / f"cycle-{name}.jpg"


def write_snapshot(
    data_dir: Path,
    view: str,
    cycle_id: int | str,
    image_bgr: NDArray[np.uint8],
    *,
    at: datetime | None = None,
    quality: int = JPEG_QUALITY,
) -> str:
    """Write the JPEG atomically under data_dir; its path relative to data_dir (OSError on I/O)."""
    rel = snapshot_relpath(view, cycle_id, at or datetime.now(UTC))
    ok, buf = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise SnapshotError(f"view {view}: snapshot of cycle {cycle_id} cannot be encoded")
    write_atomic(Path(data_dir) / rel, buf.tobytes())
    logger.info("view %s: snapshot of cycle %s written to %s", view, cycle_id, rel)
    return rel.as_posix()
