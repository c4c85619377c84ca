"""Checking encoded images (JPEG, PNG) without decoding their pixels: cheap enough to run on every image of a
capture at import, and on every training image before training."""

from __future__ import annotations

import os
import stat
import struct
import zlib
from pathlib import Path

import numpy as np

# What an image file may be before anything reads or decodes it: a regular file (a FIFO would block the reader, a
# link to /dev/zero never end), at most this many bytes, and a header of at most this many pixels (a PNG may claim
# 60000 × 60000 in 60 bytes; OpenCV then aborts the decode, or takes gigabytes).
MAX_IMAGE_BYTES = 512 * 2**20
MAX_IMAGE_PIXELS = 100_000_000


class ImageFileError(OSError):
    """An image path that must not be read: `status` is 'missing' or 'corrupt'; the message names the file."""

    def __init__(self, message: str, status: str):
        super().__init__(message)
        self.status = status


def read_image_file(path: str | Path) -> bytes:
    """The bytes of an image file, once it is known to be a regular file of at most `MAX_IMAGE_BYTES` (links
    followed); ImageFileError otherwise, or when it cannot be read."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ImageFileError(f"{path}: file not found", "missing") from None
    except OSError as exc:  # a link loop, a name too long, no permission to look
        raise ImageFileError(f"{path}: cannot be read ({exc.strerror or exc})", "corrupt") from None
    if not stat.S_ISREG(st.st_mode):
        raise ImageFileError(f"{path}: not a regular file (a device, pipe or folder), not read", "corrupt")
    if st.st_size > MAX_IMAGE_BYTES:
        raise ImageFileError(f"{path}: {st.st_size} bytes, over the {MAX_IMAGE_BYTES} bytes an image may have",
                             "corrupt")
    try:
        with open(path, "rb") as fh:
            return fh.read(MAX_IMAGE_BYTES + 1)
    except OSError as exc:
        raise ImageFileError(f"{path}: cannot be read ({exc.strerror or exc})", "corrupt") from None


def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header or a PNG's IHDR, read without decoding; None for other data."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    if data[:2] == b"\xff\xd8":
        return _jpeg_frame_size(data)
    return None


def _jpeg_frame_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) of a JPEG's frame (SOF) segment, walking the header's segments only."""
    pos, n = 2, len(data)
    while pos + 4 <= n:
        while pos < n and data[pos] == 0xFF:
            pos += 1
        if pos + 3 > n:
            return None
        marker = data[pos]
        pos += 1
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue
        if marker in (0xD9, 0xDA):  # the end, or the first scan: no frame header before it
            return None
        length = struct.unpack(">H", data[pos:pos + 2])[0]
        if marker in _SOF and pos + 7 <= n:
            h, w = struct.unpack(">HH", data[pos + 3:pos + 7])
            return (w, h) if w and h else None
        pos += max(length, 2)
    return None


def decodable(data: bytes) -> str | None:
    """Why `data` must not be handed to a decoder (its header's pixel count over `MAX_IMAGE_PIXELS`), or None."""
    size = header_size(data)
    if size is not None and size[0] * size[1] > MAX_IMAGE_PIXELS:
        return f"its header says {size[0]}x{size[1]} pixels, over the {MAX_IMAGE_PIXELS} an image may have"
    return None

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
    too_big = decodable(data)
    if too_big is not None:
        w, h = header_size(data)
        return "corrupt", w, h, too_big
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
