"""Malformed CDR for every topic the SLAM nodes subscribe to (used by bad_slam_inputs.py).

Each sample is a message the nodes must refuse even when well formed (a frame older than the
ones already tracked, a loop closure of frames nobody saw, Gaussians a kilometre out); from
it come truncated copies, copies with random bits flipped, and an oversized copy (padded past
the nodes' max_message_mb). A mutation that still decodes to a usable message is left out:
what a well-formed but wrong message gets is the validation tests' business, and a fuzzer
that sometimes sends a valid frame would make the run it disturbs irreproducible.
"""
from __future__ import annotations

import copy

import numpy as np
import yaml

from gs_conversions import names, rosmsg, rosmsg_map
from gs_core.loop import LoopClosureResult
from gs_core.map_sync import GaussianBlock, MapDelta
from gs_core.rig import Rig

TRUNCATIONS = 4
BIT_FLIPS = 4
OVERSIZED_BYTES = 12 * 2 ** 20        # the suite under test runs with max_message_mb 8


def samples(frame, rig: Rig) -> dict[str, tuple[str, str, bytes]]:
    """name -> (topic, type, CDR) of one refusable message per subscribed topic."""
    rig_frame = rosmsg.rig_frame(frame, rig)          # frame 0: out of order once tracking runs
    far = np.full((3, 3), 1e5, np.float32)
    block = GaussianBlock(np.arange(1, 4), far, np.zeros(3, np.float32), np.zeros((3, 3), np.float32),
                          np.zeros(3, np.float32), np.zeros(3, np.int64), np.zeros(3))
    update = rosmsg_map.map_update(MapDelta(10 ** 6, 10 ** 6 - 1, False, block), 1)
    loop = rosmsg_map.loop_closure(LoopClosureResult(frame=10 ** 6 + 1, partner=10 ** 6, accepted=True,
                                                     poses={10 ** 6: frame.T_world_rig_gt}), 1)
    other_rig = copy.deepcopy(rig.to_dict())
    other_rig["rig"]["name"] = "not_this_rig"
    messages = {
        "rig_frame": ("/rig/frame", names.RIG_FRAME_TYPE, rig_frame),
        "tracked_frame": (names.TRACKED_FRAME_TOPIC, names.TRACKED_FRAME_TYPE,
                          rosmsg_map.tracked_frame(rig_frame, frame.T_world_rig_gt, "keyframe", 1)),
        "map_update": (names.MAP_UPDATES_TOPIC, names.MAP_UPDATE_TYPE, update),
        "loop_proposal": (names.LOOP_PROPOSAL_TOPIC, names.LOOP_CLOSURE_TYPE, loop),
        "loop_applied": (names.LOOP_APPLIED_TOPIC, names.LOOP_CLOSURE_TYPE, loop),
        "frame_ack": (names.FRAME_ACK_TOPIC, names.FRAME_ACK_TYPE, rosmsg.frame_ack(0, 0, "fuzz")),
        "map_resync": (names.MAP_RESYNC_TOPIC, names.STRING_TYPE, rosmsg.string_msg("fuzz")),
        "calibration": ("/rig/calibration", names.STRING_TYPE, rosmsg.string_msg(yaml.safe_dump(other_rig))),
    }
    return {name: (topic, typename, rosmsg.serialize(message))
            for name, (topic, typename, message) in messages.items()}


def usable(typename: str, data: bytes, rig: Rig) -> bool:
    """Whether a node would take `data` as a message (so a fuzzer must not send it)."""
    try:
        msg = rosmsg.deserialize(data, typename)
        if typename == names.RIG_FRAME_TYPE:
            rosmsg.rig_frame_from_msg(msg, rig)
        elif typename == names.TRACKED_FRAME_TYPE:
            rosmsg.rig_frame_from_msg(msg.frame, rig)
            rosmsg.pose_from_msg(msg.pose)
        elif typename == names.MAP_UPDATE_TYPE:
            rosmsg_map.map_delta_from_msg(msg)
        elif typename == names.LOOP_CLOSURE_TYPE:
            rosmsg_map.loop_result_from_msg(msg)
        return True
    except Exception:          # noqa: BLE001 - any failure is what we are looking for
        return False


def mutations(data: bytes, typename: str, rig: Rig, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """(kind, bytes): truncated, bit-flipped and oversized copies that no node can use."""
    out = []
    for cut in sorted(rng.integers(1, len(data), TRUNCATIONS)):
        out.append(("truncated", data[:cut]))
    attempts = 0
    while sum(kind == "bit_flipped" for kind, _ in out) < BIT_FLIPS and attempts < 200:
        attempts += 1
        flipped = bytearray(data)
        # Within the first 256 bytes: lengths, encodings, sizes and stamps live there.
        for position in rng.integers(0, min(len(data), 256), 3):
            flipped[position] ^= 1 << int(rng.integers(0, 8))
        if not usable(typename, bytes(flipped), rig):
            out.append(("bit_flipped", bytes(flipped)))
    out.append(("oversized", data + bytes(OVERSIZED_BYTES)))
    return out
