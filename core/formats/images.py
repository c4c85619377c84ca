"""Checking encoded images (JPEG, PNG) without decoding their pixels: cheap enough to run on every image of a
capture at import, and on every training image before training."""

from __future__ import annotations

import struct
import zlib

import numpy as np

_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
# Bytes that may follow 0xFF inside entropy-coded data: stuffing (00), fill (FF), restarts (D0-D7), and the markers
# a progressive or multi-scan file puts between scans (tables, SOS, DRI, APPn, COM) or at its end (EOI).
_SCAN_OK = np.zeros(256, bool)
_SCAN_OK[[0x00, 0xFF, 0xC4, 0xCC, 0xD9, 0xDA, 0xDB, 0xDD, 0xDE, 0xFE, *range(0xD0, 0xD8), *range(0xE0, 0xF0)]] = True


def probe_image_bytes(data: bytes) -> tuple[str, int | None, int | None, str | None]:
    """(status 'ok' | 'corrupt', width, height, message) of an encoded image from its structure, without decoding
    pixels.

    JPEG: SOI, every segment up to the first scan (SOS) with a frame (SOF) marker among them, entropy-coded data
    free of bytes no encoder writes (0xFF followed by anything but stuffing, restarts or a marker allowed between
    scans: catches garbage inside a file with an intact header), and an EOI marker in the last bytes (truncation).
    PNG: signature, IHDR, every chunk's CRC, and IEND last. Other formats are 'corrupt'. About 1 ms for a 250 kB
    1080p JPEG (a full decode: 30-75 ms)."""
    if not data:
        return "corrupt", None, None, "empty file"
    if data[:2] == b"\xff\xd8":
        return _probe_jpeg(data)
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return _probe_png(data)
    return "corrupt", None, None, f"not a JPEG or PNG file (starts with {data[:4].hex()})"


def _probe_png(data: bytes) -> tuple[str, int | None, int | None, str | None]:
    if len(data) < 24 or data[12:16] != b"IHDR":
        return "corrupt", None, None, "PNG without an IHDR chunk"
    w, h = struct.unpack(">II", data[16:24])
    pos = 8
    while pos + 12 <= len(data):
        length = struct.unpack(">I", data[pos:pos + 4])[0]
        kind = data[pos + 4:pos + 8]
        end = pos + 12 + length
        if end > len(data):
            break
        if zlib.crc32(data[pos + 4:end - 4]) != struct.unpack(">I", data[end - 4:end])[0]:
            return "corrupt", w, h, f"PNG chunk {kind.decode('latin-1')!r} at byte {pos} fails its CRC"
        if kind == b"IEND":
            return ("ok", w, h, None) if w and h else ("corrupt", w, h, f"PNG header gives size {w}x{h}")
        pos = end
    return "corrupt", w, h, "truncated PNG (no IEND chunk at the end)"


def _probe_jpeg(data: bytes) -> tuple[str, int | None, int | None, str | None]:
    pos, n = 2, len(data)
    w = h = None
    while True:  # segments up to the first scan
        start = pos
        while pos < n and data[pos] == 0xFF:  # a marker, after any fill bytes
            pos += 1
        if pos >= n:
            return "corrupt", w, h, "truncated JPEG header (no scan)"
        if pos == start:
            return "corrupt", w, h, f"JPEG header broken at byte {pos} (a segment does not start with a marker)"
        marker = data[pos]
        pos += 1
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue
        if marker == 0xD9:
            return "corrupt", w, h, "JPEG ends before its first scan"
        if pos + 2 > n:
            return "corrupt", w, h, "truncated JPEG header"
        length = struct.unpack(">H", data[pos:pos + 2])[0]
        if length < 2:
            return "corrupt", w, h, "bad JPEG segment length"
        if pos + length > n:
            return "corrupt", w, h, "truncated JPEG (a header segment runs past the end of the file)"
        if marker in _SOF:
            if length < 7:
                return "corrupt", None, None, "truncated JPEG frame header"
            h, w = struct.unpack(">HH", data[pos + 3:pos + 7])
        if marker == 0xDA:
            if w is None:
                return "corrupt", None, None, "JPEG without a frame (SOF) marker"
            pos += length
            break
        pos += length
    if b"\xff\xd9" not in data[-1024:]:  # some writers pad or append a little after EOI
        return "corrupt", w, h, "truncated JPEG (no end-of-image marker)"
    if not w or not h:
        return "corrupt", w, h, f"JPEG frame header gives size {w}x{h}"
    scan = np.frombuffer(data, np.uint8)[pos:data.rindex(b"\xff\xd9") + 2]  # what follows EOI is not image data
    after_ff = scan[1:][scan[:-1] == 0xFF]
    bad = np.flatnonzero(~_SCAN_OK[after_ff])
    if len(bad):
        return "corrupt", w, h, (f"JPEG image data is garbled ({len(bad)} bytes no encoder writes, first "
                                 f"0xff{int(after_ff[bad[0]]):02x})")
    return "ok", w, h, None
