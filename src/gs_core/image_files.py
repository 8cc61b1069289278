"""Encoded images (PNG, JPEG) decoded only after the size they declare is checked: a
file of a few hundred kilobytes can declare 20000 x 20000 pixels and take gigabytes to
decode (a decompression bomb). And files read only when they are regular files: a FIFO in
place of an image would block the reader forever."""
from __future__ import annotations

import os
import stat
import struct
from pathlib import Path

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers: every SOFn but DHT (C4), JPG (C8) and DAC (CC)
JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
JPEG_STANDALONE_MARKERS = frozenset([0x01, *range(0xD0, 0xD9)])   # TEM, RSTn, SOI: no length field


class ImageFileError(ValueError):
    """An encoded image that is refused before (or instead of) decoding it."""


def declared_size(data: bytes) -> tuple[int, int]:
    """(width, height) that an encoded PNG or JPEG declares in its header."""
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ImageFileError("a PNG without its IHDR header")
        return struct.unpack(">II", data[16:24])
    if data.startswith(b"\xff\xd8"):
        at = 2
        while at + 4 <= len(data):
            if data[at] != 0xFF:
                raise ImageFileError(f"a JPEG with a broken marker at byte {at}")
            marker = data[at + 1]
            if marker == 0xFF:                  # fill byte
                at += 1
                continue
            if marker in JPEG_STANDALONE_MARKERS:
                at += 2
                continue
            if marker in JPEG_FRAME_MARKERS:
                if at + 9 > len(data):
                    break
                height, width = struct.unpack(">HH", data[at + 5:at + 9])
                return width, height
            if marker in (0xD9, 0xDA):          # end of image, start of scan: no frame header came
                break
            at += 2 + struct.unpack(">H", data[at + 2:at + 4])[0]
        raise ImageFileError("a JPEG without a frame header")
    raise ImageFileError("neither a PNG nor a JPEG")


def decode(data: bytes, flags: int, max_side: int) -> np.ndarray:
    """cv2.imdecode of `data` (flags as for it), once its declared size is within max_side."""
    import cv2
    width, height = declared_size(data)
    if not (0 < width <= max_side and 0 < height <= max_side):
        raise ImageFileError(f"declares {width}x{height} pixels (each side 1 to {max_side})")
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    except cv2.error as exc:
        raise ImageFileError(f"does not decode ({exc})") from exc
    if image is None:
        raise ImageFileError(f"{len(data)} bytes that do not decode")
    if image.shape[:2] != (height, width):
        raise ImageFileError(f"decodes to {image.shape[1]}x{image.shape[0]}, not its declared {width}x{height}")
    return image


def read_regular_file(path: str | Path, max_bytes: int) -> bytes:
    """A regular file's bytes, at most max_bytes of them. Opened without blocking, so that a
    FIFO or a device in its place is refused rather than waited on."""
    try:
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise ImageFileError(f"cannot open ({exc.strerror})") from exc
    with os.fdopen(descriptor, "rb") as handle:
        info = os.fstat(descriptor)
        if not stat.S_ISREG(info.st_mode):
            raise ImageFileError("is not a regular file (a FIFO, a device or a socket)")
        if info.st_size > max_bytes:
            raise ImageFileError(f"is {info.st_size} bytes, more than the {max_bytes} an image may take")
        return handle.read(max_bytes + 1)
