"""Every mcap chunk this project writes carries the CRC of its records, and a bag damaged on
disk is refused in one line instead of read as other data."""
import struct
import zlib

import pytest

from gs_conversions import rosmsg
from gs_conversions.bag_repair import reindex
from gs_conversions.bagio import BagError, RigBag, new_writer, write_bag
from gs_conversions.mcap_records import MCAP_MAGIC, OP_CHUNK, OP_FOOTER, chunk_records, records
from gs_conversions.names import STRING_TYPE
from tests.helpers import small_rig, synthetic_frames

TEXT = "the rig's calibration, exactly as it was written"


def _chunks(mcap):
    data = memoryview(mcap.read_bytes())
    found = []
    for _, opcode, body in records(data[len(MCAP_MAGIC):]):
        if opcode == OP_FOOTER:          # the closing magic follows it
            return found
        if opcode == OP_CHUNK:
            found.append(chunk_records(body))
    raise AssertionError("no footer")


def _string_bag(path, compress):
    with new_writer(path, "mcap", compress=compress) as writer:
        connection = writer.add_connection("/rig/calibration", STRING_TYPE, typestore=rosmsg.typestore())
        writer.write(connection, 1, rosmsg.serialize(rosmsg.string_msg(TEXT)))
    (mcap,) = path.glob("*.mcap")
    return mcap


@pytest.mark.parametrize("compress", [True, False])
def test_each_chunk_written_carries_the_crc_of_its_records(tmp_path, compress):
    mcap = _string_bag(tmp_path / "bag", compress)
    chunks = _chunks(mcap)
    assert chunks and all(crc == zlib.crc32(payload) != 0 for payload, _, crc in chunks)


def test_a_rig_bag_is_sealed_chunk_by_chunk(tmp_path):
    rig = small_rig()
    write_bag(tmp_path / "bag", rig, synthetic_frames(rig, 30))
    (mcap,) = (tmp_path / "bag").glob("*.mcap")
    chunks = _chunks(mcap)
    assert len(chunks) >= 2 and all(crc == zlib.crc32(payload) for payload, _, crc in chunks)


def test_one_flipped_bit_in_a_chunk_is_refused_by_reading_and_by_reindex(tmp_path):
    mcap = _string_bag(tmp_path / "bag", compress=False)
    data = bytearray(mcap.read_bytes())
    at = data.index(TEXT.encode()) + 4
    data[at] ^= 0x01                            # 'r' -> 's': still a valid string message
    mcap.write_bytes(bytes(data))
    with RigBag(tmp_path / "bag", require_rig=False) as bag:
        with pytest.raises(BagError, match="checksum"):
            list(bag.raw_messages())
    with pytest.raises(BagError, match=r"does not match its CRC"):
        reindex(mcap, tmp_path / "reindexed")
    assert struct.unpack("<I", data[len(MCAP_MAGIC) + 9 + 24:len(MCAP_MAGIC) + 9 + 28])[0] != 0
