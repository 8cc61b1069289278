"""`rigsplat bag reindex`: a readable bag from what a killed recorder left.

A recorder killed while it records leaves its mcap without the summary and footer that
close the file, and without metadata.yaml (rosbag2 writes both last); the last chunk may
be cut short where the kill or a full disk stopped the write. mcap records carry their
own length, so a forward scan finds every schema, channel and complete message that
reached the disk (of a cut chunk, the messages its readable part holds), and reindex
writes them again into a new bag with the writer every other bag here is written with.
"""
from __future__ import annotations

import mmap
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from rosbags.rosbag2.metadata import parse_qos

from . import rosmsg
from .bagio import BagError, new_writer
from .mcap_records import (MCAP_MAGIC, OP_CHANNEL, OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_MESSAGE, OP_SCHEMA,
                           RECORD_HEAD, Cursor, McapError, Truncated, checked_chunk_records, records, zstd)


@dataclass(frozen=True)
class Channel:
    topic: str
    msgtype: str
    offered_qos: str = ""     # rosbag2's offered_qos_profiles (YAML), what makes a topic latched


@dataclass
class ScanReport:
    messages: int = 0
    ending: str = "no_summary"      # complete (had its summary) | no_summary | cut (inside a record)
    cut_at: int | None = None       # file offset of the record that was cut
    left_out: int = 0               # complete messages not written again (see skipped)
    skipped: dict[str, str] = field(default_factory=dict)   # topic -> why its messages were left out

    @property
    def kept(self) -> int:
        return self.messages - self.left_out

    @property
    def tail_cut(self) -> bool:
        return self.ending == "cut"


def _metadata(cursor: Cursor) -> dict[str, str]:
    """An mcap string map (its byte length, then key and value strings)."""
    (size,) = cursor.unpack("<I")
    entries = Cursor(cursor.take(size))
    found = {}
    while entries.pos < size:
        key = entries.string()
        found[key] = entries.string()
    return found


def scan_mcap(data: memoryview, on_channel: Callable[[int, Channel], None],
              on_message: Callable[[int, int, memoryview], None]) -> ScanReport:
    """Walk an mcap's records in file order: on_channel(id, Channel) for each channel and
    on_message(channel id, log time ns, CDR bytes) for each complete message."""
    if bytes(data[:len(MCAP_MAGIC)]) != MCAP_MAGIC:
        raise BagError("not an mcap file (it does not start with the mcap magic)")
    report = ScanReport()
    schemas: dict[int, str] = {}

    def handle(opcode: int, body: memoryview) -> None:
        try:
            parse(opcode, Cursor(body), body)
        except Truncated:
            # A record that is whole but too short for its own fields: damage, not a cut.
            raise BagError(f"a malformed record (opcode {opcode:#04x}, {len(body)} bytes)") from None

    def parse(opcode: int, cursor: Cursor, body: memoryview) -> None:
        if opcode == OP_SCHEMA:
            (schema_id,) = cursor.unpack("<H")
            schemas[schema_id] = cursor.string()
        elif opcode == OP_CHANNEL:
            channel_id, schema_id = cursor.unpack("<HH")
            topic, _encoding = cursor.string(), cursor.string()
            on_channel(channel_id, Channel(topic, schemas.get(schema_id, ""),
                                           _metadata(cursor).get("offered_qos_profiles", "")))
        elif opcode == OP_MESSAGE:
            channel_id, _, log_time, _ = cursor.unpack("<HIQQ")
            on_message(channel_id, log_time, body[cursor.pos:])
            report.messages += 1

    def handle_chunk(body: memoryview, offset: int) -> bool:
        """The chunk's records; False where they end inside a record."""
        try:
            for _, opcode, inner in records(checked_chunk_records(body, offset)):
                handle(opcode, inner)
        except Truncated:
            return False
        except McapError as exc:
            raise BagError(str(exc)) from None
        return True

    file_records = data[len(MCAP_MAGIC):]
    try:
        for offset, opcode, body in records(file_records):
            if opcode in (OP_DATA_END, OP_FOOTER):
                report.ending = "complete"
                break
            if opcode != OP_CHUNK:
                handle(opcode, body)
            elif not handle_chunk(body, len(MCAP_MAGIC) + offset):
                report.ending, report.cut_at = "cut", len(MCAP_MAGIC) + offset
                break
    except Truncated as cut:
        cut_offset = cut.offset          # `cut` itself is unbound once the except clause ends
        report.ending, report.cut_at = "cut", len(MCAP_MAGIC) + cut_offset
        if file_records[cut_offset] == OP_CHUNK:
            _salvage(lambda: handle_chunk(file_records[cut_offset + RECORD_HEAD:], len(MCAP_MAGIC) + cut_offset))
    return report


def _salvage(read: Callable[[], object]) -> None:
    """What a cut chunk still yields; a header or stream cut too short to decode yields nothing."""
    try:
        read()
    except (Truncated, BagError, zstd.ZstdError, RuntimeError, ValueError):
        pass


@dataclass
class ReindexReport:
    output: Path
    kept_original: Path | None
    scans: dict[str, ScanReport]

    @property
    def messages(self) -> int:
        return sum(scan.kept for scan in self.scans.values())

    def summary(self) -> str:
        lines = [f"reindexed {self.output}: recovered {self.messages} messages"]
        for name, scan in self.scans.items():
            ending = {"complete": "it ended with its summary",
                      "no_summary": "it ended between two records, without its summary",
                      "cut": f"its tail was cut: the record at byte {scan.cut_at} is incomplete; "
                             "the complete messages it holds were kept, the rest is lost"}[scan.ending]
            lines.append(f"  {name}: {scan.kept} messages; {ending}")
            if scan.left_out:
                lines.append(f"  left out {scan.left_out} messages: " +
                             "; ".join(f"{topic}: {why}" for topic, why in scan.skipped.items()))
        if self.kept_original is not None:
            lines.append(f"the recorder's files are kept in {self.kept_original} (delete them once the bag reads)")
        return "\n".join(lines)


def _copy_mcap(source: Path, writer) -> ScanReport:
    """Every complete message of `source` into the open bag writer."""
    store = rosmsg.typestore()
    connections: dict[int, object] = {}
    by_topic = {c.topic: c for c in writer.connections}
    skipped: dict[str, str] = {}

    def on_channel(channel_id: int, channel: Channel) -> None:
        known = by_topic.get(channel.topic)
        if known is not None and known.msgtype == channel.msgtype:
            connections[channel_id] = known
            return
        try:
            qos = parse_qos(channel.offered_qos) if channel.offered_qos else []
            connection = writer.add_connection(channel.topic, channel.msgtype, typestore=store,
                                               offered_qos_profiles=qos)
        except Exception as exc:        # a type this typestore does not know, a topic under two types
            skipped[channel.topic] = f"{channel.msgtype}: {exc}"
            return
        connections[channel_id] = by_topic[channel.topic] = connection

    left_out = 0

    def on_message(channel_id: int, log_time: int, data: memoryview) -> None:
        nonlocal left_out
        connection = connections.get(channel_id)
        if connection is None:
            left_out += 1
            skipped.setdefault(f"channel {channel_id}", "no channel record (or a type left out)")
            return
        writer.write(connection, log_time, bytes(data))

    with open(source, "rb") as stream:
        if os.fstat(stream.fileno()).st_size < len(MCAP_MAGIC):
            raise BagError("empty, or shorter than the mcap magic")
        # Mapped, not read: a recording can be larger than the memory.
        damage = None
        with mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ) as mapped:
            data = memoryview(mapped)
            try:
                report = scan_mcap(data, on_channel, on_message)
            except BagError as exc:      # raised once its traceback no longer holds views of the map
                damage = str(exc)
            finally:
                data.release()
        if damage is not None:
            raise BagError(damage)
    report.skipped, report.left_out = skipped, left_out
    return report


def reindex(bag: str | Path, output: str | Path | None = None) -> ReindexReport:
    """A readable bag (mcap + metadata.yaml) from the mcap files of `bag` (a folder a recorder
    left, or one .mcap file). output None: in place, the recorder's files kept in BAG.unindexed."""
    bag = Path(bag)
    if not bag.exists():
        raise BagError(f"{bag}: no such bag")
    sources = [bag] if bag.is_file() else sorted(bag.glob("*.mcap"))
    if not sources:
        raise BagError(f"{bag}: no .mcap file to reindex")
    if output is None and bag.is_file():
        raise BagError(f"{bag}: a single file is reindexed into a new bag: give -o OUT")
    kept = None
    if output is None:
        kept = bag.with_name(bag.name + ".unindexed")
        if kept.exists():
            raise BagError(f"{kept}: already exists (from an earlier reindex?); move it away first")
        os.rename(bag, kept)
        sources = [kept / source.name for source in sources]
        output = bag
    output = Path(output)
    try:
        scans = {}
        with new_writer(output, "mcap") as writer:
            for source in sources:
                try:
                    scans[source.name] = _copy_mcap(source, writer)
                except BagError as exc:
                    raise BagError(f"{source}: {exc}") from exc
    except BaseException:
        if kept is not None:       # put the recorder's files back where they were
            shutil.rmtree(output, ignore_errors=True)
            os.rename(kept, bag)
        raise
    return ReindexReport(output, kept, scans)
