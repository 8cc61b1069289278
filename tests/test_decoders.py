"""Bounded decoders: an image or a bag chunk is refused on the size it declares, before it
is decoded (a few hundred kilobytes can declare gigabytes), and a FIFO in place of an image
is refused, not waited on."""
from __future__ import annotations

import os
import struct
import zlib

import cv2
import numpy as np
import pytest

from gs_conversions import mcap_records
from gs_conversions.image_transport import compressed_color_to_numpy
from gs_conversions.rosmsg import MessageError, msg_class
from gs_core import image_files
from gs_core.dataset import DatasetError, read_depth, read_rgb
from tests.helpers import refusal_without_blocking


def _png(width: int, height: int) -> bytes:
    ok, data = cv2.imencode(".png", np.full((3, 4, 3), 77, np.uint8))
    assert ok
    data = bytearray(data.tobytes())
    data[16:24] = struct.pack(">II", width, height)      # the IHDR a bomb declares
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    return bytes(data)


def test_the_declared_size_of_a_png_and_a_jpeg_is_read_from_the_header():
    image = np.random.default_rng(0).integers(0, 255, (37, 53, 3), dtype=np.uint8)
    for extension in (".png", ".jpg"):
        ok, data = cv2.imencode(extension, image)
        assert ok and image_files.declared_size(data.tobytes()) == (53, 37)
        np.testing.assert_array_equal(image_files.decode(data.tobytes(), cv2.IMREAD_COLOR, 64).shape, image.shape)
    with pytest.raises(image_files.ImageFileError, match="neither a PNG nor a JPEG"):
        image_files.declared_size(b"BM" + bytes(100))


def test_an_image_file_declaring_20000_pixels_a_side_is_refused_before_decoding(tmp_path):
    path = tmp_path / "bomb.png"
    path.write_bytes(_png(20000, 20000))
    with pytest.raises(DatasetError, match="declares 20000x20000 pixels"):
        read_rgb(path)
    with pytest.raises(DatasetError, match="declares 20000x20000 pixels"):
        read_depth(path, 1000.0)
    message = msg_class("sensor_msgs/msg/CompressedImage")(header=None, format="rgb8; png compressed bgr8",
                                                           data=np.frombuffer(_png(20000, 20000), np.uint8))
    with pytest.raises(MessageError, match="20000x20000") as refused:
        compressed_color_to_numpy(message)
    assert refused.value.reason == "bad_size"
    # a header that lies the other way: the decoded image must be what it declared
    path.write_bytes(_png(5, 3))
    with pytest.raises(DatasetError, match="do not decode|not its declared 5x3"):
        read_rgb(path)


def test_a_fifo_in_place_of_an_image_is_refused_not_waited_on(tmp_path):
    fifo = tmp_path / "000000.png"
    os.mkfifo(fifo)
    assert "not a regular file" in refusal_without_blocking(lambda: read_rgb(fifo), DatasetError)


def _chunk(declared: int, compressed: bytes) -> memoryview:
    name = b"zstd"
    return memoryview(struct.pack("<QQQI", 0, 0, declared, 0) + struct.pack("<I", len(name)) + name
                      + struct.pack("<Q", len(compressed)) + compressed)


def test_a_bag_chunk_expands_no_further_than_it_declares():
    bomb = mcap_records.zstd.compress(bytes(256 << 20))           # 256 MiB of zeros in a few KiB
    assert len(bomb) < 64 << 10
    assert len(mcap_records.chunk_records(_chunk(4096, bomb))[0]) == 4096
    with pytest.raises(mcap_records.McapError, match="declares"):
        mcap_records.chunk_records(_chunk(mcap_records.MAX_CHUNK_BYTES + 1, bomb))
