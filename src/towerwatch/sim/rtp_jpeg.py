"""RFC 2435 packetization of baseline JPEG frames (RTP payload type 26) for the simulated cameras.

A JPEG from `cv2.imencode` is parsed once: its quantization tables travel in-band (Q = 255,
"dynamic tables", in the first packet of each frame) and its entropy-coded scan is cut into
fragments that, with the 12-byte RTP header, fit `max_packet_bytes`. Only what RFC 2435 types
0 (4:2:2) and 1 (4:2:0) describe is accepted: baseline, 3 components, 8-bit tables, the standard
Huffman tables, no restart markers.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

PAYLOAD_TYPE_JPEG = 26
RTP_CLOCK_HZ = 90_000
RTP_HEADER_BYTES = 12
JPEG_HEADER_BYTES = 8  # RFC 2435 main header
QTABLE_HEADER_BYTES = 4  # RFC 2435 quantization table header
Q_DYNAMIC = 255  # tables in-band in every frame, not to be cached by the receiver

_SOI, _EOI, _SOF0, _DHT, _DQT, _DRI, _SOS = 0xD8, 0xD9, 0xC0, 0xC4, 0xDB, 0xDD, 0xDA
_SOF_OTHER = {0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
# Lengths of the four standard Huffman table segments (JPEG Annex K), as libjpeg writes them.
_STANDARD_DHT_BYTES = (29, 179, 29, 179)


class JpegFormatError(ValueError):
    """The JPEG cannot be carried by RFC 2435 types 0/1 (progressive, grayscale, odd tables...)."""


@dataclass(frozen=True)
class JpegParts:
    """What RFC 2435 carries of one baseline JPEG: type, size, tables and scan data."""

    rtp_type: int  # 0: 4:2:2, 1: 4:2:0
    width_px: int
    height_px: int
    qtables: bytes  # luma then chroma table, 64 bytes each, zig-zag order as in DQT
    scan: bytes  # entropy-coded data after the SOS header, without EOI


def encode_jpeg(image_bgr: np.ndarray, quality: int = 85) -> bytes:
    """Encode a BGR uint8 image as a baseline 4:2:0 JPEG with standard Huffman tables."""
    params = [
        cv2.IMWRITE_JPEG_QUALITY,
        int(quality),
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420,
        cv2.IMWRITE_JPEG_PROGRESSIVE,
        0,
        cv2.IMWRITE_JPEG_OPTIMIZE,
        0,
        cv2.IMWRITE_JPEG_RST_INTERVAL,
        0,
    ]
    ok, buf = cv2.imencode(".jpg", image_bgr, params)
    if not ok:
        raise JpegFormatError(f"cv2.imencode failed for an image of shape {image_bgr.shape}")
    return buf.tobytes()


def _parse_dqt(segment: bytes, tables: dict[int, bytes]) -> None:
    i = 0
    while i < len(segment):
        precision, table_id = segment[i] >> 4, segment[i] & 0x0F
        if precision != 0:
            raise JpegFormatError("16-bit quantization tables are not supported")
        tables[table_id] = segment[i + 1 : i + 65]
        i += 65


def _parse_sof0(segment: bytes) -> tuple[int, int, int]:
    height, width, n_components = struct.unpack_from("!HHB", segment, 1)
    if segment[0] != 8 or n_components != 3:
        raise JpegFormatError("need 8-bit samples and 3 components (YCbCr)")
    comps = [segment[6 + 3 * k : 9 + 3 * k] for k in range(3)]
    sampling = [(c[1] >> 4, c[1] & 0x0F) for c in comps]
    qt_ids = [c[2] for c in comps]
    if sampling[1:] != [(1, 1), (1, 1)] or qt_ids != [0, 1, 1]:
        raise JpegFormatError(f"unsupported chroma layout {sampling}, tables {qt_ids}")
    if sampling[0] == (2, 1):
        rtp_type = 0
    elif sampling[0] == (2, 2):
        rtp_type = 1
    else:
        raise JpegFormatError(f"luma sampling {sampling[0]} is neither 4:2:2 nor 4:2:0")
    if width % 8 or height % 8 or not (0 < width <= 2040 and 0 < height <= 2040):
        raise JpegFormatError(f"size {width}x{height} must be multiples of 8 up to 2040")
    return rtp_type, width, height


def parse_baseline_jpeg(jpeg: bytes) -> JpegParts:
    """Split a baseline JPEG into the fields RFC 2435 sends; JpegFormatError if it cannot."""
    if jpeg[:2] != b"\xff\xd8":
        raise JpegFormatError("not a JPEG (no SOI marker)")
    tables: dict[int, bytes] = {}
    sof: tuple[int, int, int] | None = None
    dht_lengths: list[int] = []
    i = 2
    while i + 4 <= len(jpeg):
        if jpeg[i] != 0xFF:
            raise JpegFormatError(f"expected a marker at byte {i}")
        marker = jpeg[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        (length,) = struct.unpack_from("!H", jpeg, i + 2)
        segment = jpeg[i + 4 : i + 2 + length]
        if marker == _DQT:
            _parse_dqt(segment, tables)
        elif marker == _SOF0:
            sof = _parse_sof0(segment)
        elif marker in _SOF_OTHER:
            raise JpegFormatError(f"not baseline (SOF marker 0x{marker:02X})")
        elif marker == _DHT:
            dht_lengths.append(length - 2)
        elif marker == _DRI:
            raise JpegFormatError("restart markers need RFC 2435 types 64-127")
        elif marker == _SOS:
            if sof is None or set(tables) != {0, 1}:
                raise JpegFormatError("scan before frame header or without two tables")
            if tuple(dht_lengths) != _STANDARD_DHT_BYTES:
                raise JpegFormatError("non-standard Huffman tables (encode without optimize)")
            scan = jpeg[i + 2 + length :]
            if scan.endswith(b"\xff\xd9"):
                scan = scan[:-2]
            rtp_type, width, height = sof
            return JpegParts(rtp_type, width, height, tables[0] + tables[1], scan)
        i += 2 + length
    raise JpegFormatError("no scan (SOS marker) found")


def rtp_payloads(parts: JpegParts, max_packet_bytes: int = 1400) -> list[bytes]:
    """RFC 2435 payloads (JPEG header, tables in the first, scan fragments) for one frame."""
    first_extra = QTABLE_HEADER_BYTES + len(parts.qtables)
    room = max_packet_bytes - RTP_HEADER_BYTES - JPEG_HEADER_BYTES
    if room - first_extra < 64:
        raise ValueError(f"max_packet_bytes={max_packet_bytes} is too small")
    w8, h8 = parts.width_px // 8, parts.height_px // 8
    payloads = []
    offset = 0
    while offset < len(parts.scan) or offset == 0:
        head = struct.pack("!I", offset & 0xFFFFFF)  # type-specific = 0, 24-bit offset
        head += bytes((parts.rtp_type, Q_DYNAMIC, w8, h8))
        if offset == 0:
            head += struct.pack("!BBH", 0, 0, len(parts.qtables)) + parts.qtables
            take = room - first_extra
        else:
            take = room
        payloads.append(head + parts.scan[offset : offset + take])
        offset += take
    return payloads
