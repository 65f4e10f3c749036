"""RFC 2435 packetizer: cv2 JPEGs are carried intact; what types 0/1 cannot carry is refused."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from towerwatch.sim.rtp_jpeg import (
    JpegFormatError,
    encode_jpeg,
    parse_baseline_jpeg,
    rtp_payloads,
)


def _image(h: int = 1080, w: int = 1920) -> np.ndarray:
    rng = np.random.default_rng(3)
    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 2)


def _imencode(img: np.ndarray, *params: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85, *params])
    assert ok
    return buf.tobytes()


def test_full_hd_jpeg_is_type_1_with_both_tables_and_the_whole_scan() -> None:
    jpeg = encode_jpeg(_image())
    parts = parse_baseline_jpeg(jpeg)
    assert (parts.rtp_type, parts.width_px, parts.height_px) == (1, 1920, 1080)
    assert len(parts.qtables) == 128
    assert jpeg.endswith(parts.scan + b"\xff\xd9")  # everything after the SOS header but EOI


def test_422_is_type_0() -> None:
    jpeg = _imencode(
        _image(64, 64), cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422
    )
    assert parse_baseline_jpeg(jpeg).rtp_type == 0


def test_payloads_fit_the_packet_size_and_reassemble_to_the_scan() -> None:
    parts = parse_baseline_jpeg(encode_jpeg(_image()))
    payloads = rtp_payloads(parts, max_packet_bytes=1400)
    assert len(payloads) > 10
    scan = b""
    for k, p in enumerate(payloads):
        assert 12 + len(p) <= 1400
        offset = struct.unpack("!I", p[:4])[0] & 0xFFFFFF
        rtp_type, q, w8, h8 = p[4:8]
        assert (offset, rtp_type, w8, h8) == (len(scan), 1, 240, 135)
        assert q >= 128  # tables travel in-band
        data = p[8:]
        if k == 0:
            mbz, precision, length = struct.unpack("!BBH", data[:4])
            assert (mbz, precision, length) == (0, 0, 128)
            assert data[4:132] == parts.qtables
            data = data[132:]
        scan += data
    assert scan == parts.scan


@pytest.mark.parametrize(
    ("params", "why"),
    [
        ((cv2.IMWRITE_JPEG_PROGRESSIVE, 1), "baseline"),
        ((cv2.IMWRITE_JPEG_OPTIMIZE, 1), "Huffman"),
        ((cv2.IMWRITE_JPEG_RST_INTERVAL, 4), "restart"),
        ((cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444), "sampling"),
    ],
)
def test_what_types_0_and_1_cannot_carry_is_refused(params: tuple[int, int], why: str) -> None:
    with pytest.raises(JpegFormatError, match=why):
        parse_baseline_jpeg(_imencode(_image(64, 64), *params))


def test_grayscale_and_odd_sizes_are_refused() -> None:
    with pytest.raises(JpegFormatError, match="3 components"):
        parse_baseline_jpeg(_imencode(_image(64, 64)[:, :, 0]))
    with pytest.raises(JpegFormatError, match="multiples of 8"):
        parse_baseline_jpeg(encode_jpeg(_image(60, 64)))
    with pytest.raises(JpegFormatError, match="SOI"):
        parse_baseline_jpeg(b"not a jpeg")
