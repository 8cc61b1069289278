"""`rigsplat bag reindex`: what a killed recorder leaves (an mcap without metadata.yaml or
summary, its last chunk possibly cut) made a readable bag again; one test kills a real
`rigsplat bag record` over DDS."""
import os
import signal
import sys
import time

import pytest
from rosbags.rosbag2 import Reader

from gs_conversions.bag_repair import reindex, scan_mcap
from gs_conversions.mcap_records import OP_CHUNK, records
from gs_conversions.bagio import MCAP_MAGIC, BagError, RigBag, write_bag
from rigsplat.cli import main
from tests.helpers import small_rig, synthetic_frames
from tests.ros_processes import Process, start_node


def _messages(bag):
    with Reader(bag) as reader:
        return [(c.topic, stamp, bytes(data)) for c, stamp, data in reader.messages()]


def _offered_qos(bag):
    with Reader(bag) as reader:
        return {c.topic: c.ext.offered_qos_profiles for c in reader.connections}


def _recording(tmp_path, frames=40):
    """A complete bag (several 1 MiB chunks) and the bytes of its mcap."""
    rig = small_rig()
    tmp_path.mkdir(exist_ok=True)
    full = tmp_path / "full"
    write_bag(full, rig, synthetic_frames(rig, frames))
    (mcap,) = full.glob("*.mcap")
    return full, mcap.read_bytes()


def _killed_recording(tmp_path, data: bytes, size: int):
    """What a recorder killed after `size` bytes leaves: the mcap's start, no metadata.yaml."""
    bag = tmp_path / "killed"
    bag.mkdir()
    (bag / "killed.mcap").write_bytes(data[:size])
    return bag


def _chunk_offsets(data: bytes) -> list[tuple[int, int]]:
    """(start, end) file offsets of the chunk records."""
    body = memoryview(data)[len(MCAP_MAGIC):]
    offsets = []
    try:
        for offset, opcode, record in records(body):
            if opcode == OP_CHUNK:
                start = len(MCAP_MAGIC) + offset
                offsets.append((start, start + 9 + len(record)))
    except Exception:
        pass
    return offsets


def test_bag_info_on_a_killed_recording_says_to_reindex(tmp_path, capsys):
    _, data = _recording(tmp_path, frames=5)
    bag = _killed_recording(tmp_path, data, len(data) // 2)
    assert main(["bag", "info", str(bag)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"run `rigsplat bag reindex {bag}`" in err and "metadata.yaml" in err and "\n" not in err, err
    full, _ = _recording(tmp_path / "other", frames=5)        # metadata.yaml there, the mcap cut
    (mcap,) = full.glob("*.mcap")
    mcap.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=f"{mcap.name} has no closing summary.*run `rigsplat bag reindex {full}`"):
        RigBag(full)
    reindex(full)
    with RigBag(full) as reader:
        assert reader.message_count > 0


def _in_file_order(data: bytes) -> list[tuple[int, int, bytes]]:
    messages = []
    scan_mcap(memoryview(data), lambda *_: None, lambda cid, stamp, cdr: messages.append((cid, stamp, bytes(cdr))))
    return messages


def test_reindex_of_a_cut_chunk_keeps_every_message_before_the_cut(tmp_path):
    full, data = _recording(tmp_path)
    chunks = _chunk_offsets(data)
    assert len(chunks) >= 2, chunks
    second_start, second_end = chunks[1]
    cut = (second_start + second_end) // 2            # half of the second chunk reached the disk
    bag = _killed_recording(tmp_path, data, cut)
    report = reindex(bag)
    (scan,) = report.scans.values()
    assert scan.tail_cut and scan.cut_at == second_start, scan
    written = _in_file_order(data)
    assert sorted(m[1:] for m in written) == sorted(m[1:] for m in _messages(full))     # the scan reads all
    first_chunk = len(_in_file_order(data[:chunks[0][1]]))
    # All of chunk 1, and of the cut chunk the messages its readable half decodes to.
    assert first_chunk < report.messages < len(written), (first_chunk, report.messages, len(written))
    assert _in_file_order(data[:cut]) == written[:report.messages]      # a prefix, each byte for byte
    recovered = _messages(bag)
    assert sorted(recovered) == sorted(m for m in _messages(full) if m in set(recovered))
    assert len(recovered) == report.messages
    assert (tmp_path / "killed.unindexed" / "killed.mcap").read_bytes() == data[:cut]   # nothing thrown away
    with RigBag(bag) as reader:                       # the rig and frames of a readable bag
        assert reader.rig.camera_names == ("up", "mid", "down")
        frames = list(reader.frames())
    assert len(frames) >= first_chunk // 11           # 11 messages a frame


def _messages_in(data: bytes, folder):
    """The messages a prefix of an mcap holds, read through reindex -o (the prefix untouched)."""
    folder.mkdir()
    (folder / "part.mcap").write_bytes(data)
    reindex(folder / "part.mcap", folder / "bag")
    return _messages(folder / "bag")


def test_reindex_of_a_recording_cut_between_chunks_or_complete(tmp_path):
    full, data = _recording(tmp_path)
    chunks = _chunk_offsets(data)
    between = _killed_recording(tmp_path, data, chunks[1][0])   # killed after chunk 1 and its indexes
    (scan,) = reindex(between).scans.values()
    assert scan.ending == "no_summary" and not scan.tail_cut
    assert _messages(between) == _messages_in(data[:chunks[0][1]], tmp_path / "first")

    complete = tmp_path / "complete"                            # only metadata.yaml lost
    complete.mkdir()
    (complete / "complete.mcap").write_bytes(data)
    report = reindex(complete, tmp_path / "copy")
    (scan,) = report.scans.values()
    assert scan.ending == "complete" and report.messages == len(_messages(full))
    assert sorted(_messages(tmp_path / "copy")) == sorted(_messages(full))
    assert _offered_qos(tmp_path / "copy") == _offered_qos(full)             # /tf_static stays latched
    assert not (complete / "metadata.yaml").exists()            # -o leaves the source as it was


def test_reindex_refuses_what_is_not_a_recording_in_one_line(tmp_path, capsys):
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "junk.mcap").write_bytes(b"not an mcap at all, just text")
    assert main(["bag", "reindex", str(junk)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rigsplat: error: ") and "junk.mcap" in err and "\n" not in err, err
    assert (junk / "junk.mcap").exists() and not (tmp_path / "junk.unindexed").exists()   # put back
    assert main(["bag", "reindex", str(tmp_path / "nothing")]) == 2
    assert "no such bag" in capsys.readouterr().err


# --- a real recorder, killed ----------------------------------------------------------------
RECORDED = ["/rig/up/color/image_raw", "/rig/up/depth/image_rect_raw", "/rig/mid/color/image_raw",
            "/rig/mid/depth/image_rect_raw", "/rig/down/color/image_raw", "/rig/down/depth/image_rect_raw",
            "/rig/up/color/camera_info", "/rig/mid/color/camera_info", "/rig/down/color/camera_info",
            "/rig/motor/joint_states", "/tf_static", "/rig/calibration"]


def test_a_recorder_killed_while_it_records_leaves_a_bag_that_reindex_makes_readable(tmp_path, capsys):
    bag = tmp_path / "recording"
    recorder = Process("recorder", [sys.executable, "-m", "rigsplat.cli", "bag", "record", *RECORDED, "-o", str(bag)],
                       tmp_path)
    driver = None
    try:
        assert recorder.wait_for_log("recorder ready", 30), recorder.log()
        driver = start_node("rig_driver.node", tmp_path, {
            "source": "sim", "sim_frames": 200, "sim_width": 64, "sim_height": 48, "rate": 1.0,
            "wait_for_subscribers": 1, "wait_for_topic": "/rig/down/depth/image_rect_raw"})
        (mcap,) = _wait_for(lambda: list(bag.glob("*.mcap")), 30)
        # At least two chunks (1 MiB each, before compression) on disk, the recorder still busy.
        assert _wait_for(lambda: mcap.stat().st_size > 400_000 or driver.popen.poll() is not None, 150)
        assert driver.popen.poll() is None, "the driver finished before the recorder had written enough"
        os.kill(recorder.popen.pid, signal.SIGKILL)
        assert recorder.wait(10) == -signal.SIGKILL
    finally:
        if driver is not None:
            driver.stop()
        recorder.stop()
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(BagError, match="rigsplat bag reindex"):
        RigBag(bag)
    assert main(["bag", "reindex", str(bag)]) == 0
    summary = capsys.readouterr().out
    assert "recovered" in summary, summary
    recovered = int(summary.split("recovered ")[1].split()[0])
    with RigBag(bag) as reader:
        assert reader.message_count == recovered > 100
        assert reader.rig.camera_names == ("up", "mid", "down")      # the latched calibration survived
        frames = list(reader.frames())
    assert len(frames) >= 5 and frames[-1].images["mid"].rgb.shape == (48, 64, 3), len(frames)


def _wait_for(condition, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    return condition()
