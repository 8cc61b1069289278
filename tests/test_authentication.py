"""The suite's message tags: what is signed under the run's key verifies, anything else does not."""
import numpy as np
import pytest

from gs_conversions import rosmsg, rosmsg_map
from gs_conversions.authentication import (KEY_ENV, SIGNED_TYPES, TAG_BYTES, Authenticator, AuthKeyError, new_key,
                                           strip_text_tag)
from gs_core.loop import LoopClosureResult
from gs_core.map_sync import GaussianBlock, MapDelta
from gs_core.rig import Rig, default_rig
from tests.helpers import small_rig, synthetic_frames


def _key() -> Authenticator:
    return Authenticator(bytes.fromhex(new_key()))


def _messages() -> dict[str, bytes]:
    rig = small_rig()
    frame = synthetic_frames(rig, count=1)[0]
    block = GaussianBlock(np.arange(1, 4), np.zeros((3, 3), np.float32), np.zeros(3, np.float32),
                          np.zeros((3, 3), np.float32), np.zeros(3, np.float32), np.zeros(3, np.int64), np.zeros(3))
    messages = [rosmsg.frame_ack(4, 1_700_000_000_123_456_789, "gs_mapper"),
                rosmsg_map.tracked_frame(rosmsg.rig_frame(frame, rig), frame.T_world_rig_gt, "keyframe", 5),
                rosmsg_map.loop_closure(LoopClosureResult(frame=9, partner=1, accepted=True,
                                                          poses={1: np.eye(4)}), 7),
                rosmsg_map.map_update(MapDelta(3, 2, False, block), 8)]
    return {m.__msgtype__: rosmsg.serialize(m) for m in messages}


def test_every_signed_type_verifies_under_its_key_and_decodes_as_before():
    auth, messages = _key(), _messages()
    assert set(messages) == set(SIGNED_TYPES)
    for typename, data in messages.items():
        signed = auth.sign(typename, data)
        assert len(signed) == len(data) and signed != data          # the tag fills the zeroed last field
        assert auth.verify(typename, signed), typename
        decoded = rosmsg.deserialize(signed, typename)
        assert bytes(decoded.auth_tag) == signed[-TAG_BYTES:]
        assert rosmsg.serialize(decoded) == signed                  # nothing else changed


def test_unsigned_tampered_other_key_and_other_type_do_not_verify():
    auth, messages = _key(), _messages()
    ack_type = "gs_interfaces/msg/FrameAck"
    signed = auth.sign(ack_type, messages[ack_type])
    assert not auth.verify(ack_type, messages[ack_type])            # unsigned (a zero tag)
    assert not _key().verify(ack_type, signed)                       # another run's key
    flipped = bytearray(signed)
    flipped[20] ^= 1                                                 # one bit of the frame index or stamp
    assert not auth.verify(ack_type, bytes(flipped))
    assert not auth.verify(ack_type, signed[:10])                    # shorter than a tag
    # the same bytes under another type's name: the tag covers the type too
    tracked = "gs_interfaces/msg/TrackedFrame"
    assert not auth.verify(tracked, auth.sign(ack_type, messages[tracked]))


def test_padding_a_middleware_appended_is_not_part_of_what_was_signed():
    """Fast DDS pads to a multiple of 4 bytes with zeros after the tag (an 82-byte ack arrives
    as 84, the options still 0); a middleware may also count the padding in the options."""
    auth = _key()
    ack_type = "gs_interfaces/msg/FrameAck"
    for consumer in ("gs_mapper", "a", "ab", "abc", "abcd"):
        signed = auth.sign(ack_type, rosmsg.serialize(rosmsg.frame_ack(4, 1_700_000_000_123_456_789, consumer)))
        for pad in range(4):
            assert auth.verify(ack_type, signed + b"\0" * pad), (consumer, pad)
            counted = signed[:3] + bytes([signed[3] | pad]) + signed[4:] + b"\0" * pad
            assert auth.verify(ack_type, counted), (consumer, pad)
        assert not auth.verify(ack_type, signed + b"\x01")             # not padding


def test_a_tag_that_ends_in_zero_bytes_still_verifies_when_padded():
    auth, ack_type = _key(), "gs_interfaces/msg/FrameAck"
    stamp = 0
    while True:                                 # a message whose tag ends in a zero byte (1 in 256)
        signed = auth.sign(ack_type, rosmsg.serialize(rosmsg.frame_ack(4, stamp, "gs_mapper")))
        if signed[-1] == 0:
            break
        stamp += 1
    assert auth.verify(ack_type, signed) and auth.verify(ack_type, signed + b"\0\0")


def test_without_a_key_nothing_is_signed_and_everything_is_taken():
    off, messages = Authenticator(None), _messages()
    for typename, data in messages.items():
        assert off.sign(typename, data) == data and off.verify(typename, data)
    assert off.sign_text("a: 1\n") == "a: 1\n" and off.verify_text("anything")


def test_a_calibration_text_is_signed_in_a_comment_the_yaml_reader_ignores():
    auth, rig = _key(), default_rig(64, 48)
    text = auth.sign_text(rig.to_yaml())
    assert auth.verify_text(text) and not _key().verify_text(text)
    assert Rig.from_yaml(text, "test").to_yaml() == rig.to_yaml()
    assert not auth.verify_text(rig.to_yaml())                       # unsigned
    assert not auth.verify_text(text.replace("name: up", "name: upp"))
    assert strip_text_tag(text) == rig.to_yaml()
    resigned = _key()
    assert resigned.verify_text(resigned.sign_text(text))            # a replayed, signed text re-signed


def test_a_key_in_the_environment_must_be_a_key():
    assert not Authenticator.from_environment({}).enabled
    assert Authenticator.from_environment({KEY_ENV: new_key()}).enabled
    for bad in ("abc", "zz" * 32, "00" * 31):
        with pytest.raises(AuthKeyError, match=KEY_ENV):
            Authenticator.from_environment({KEY_ENV: bad})
    with pytest.raises(ValueError, match="auth_tag"):
        _key().sign("std_msgs/msg/String", b"\0" * 64)
