"""Who may steer a run: an HMAC-SHA256 tag, under a key shared by the suite's own processes,
on every message that one node takes as another node's word.

DDS lets anyone on the domain publish on any topic. rclpy (Jazzy) hands a subscription no
publisher GID, and the wheels have no SROS2, so the suite cannot tell the mapper's
acknowledgement from a peer's by where it came from. It tells them apart by what they
carry: `rigsplat launch` makes a random key for each run and gives it to the nodes it
starts (environment variable RIGSPLAT_AUTH_KEY, 64 hex digits; set it beforehand to share
it with processes started otherwise, such as `rigsplat bag play --lockstep`). A node with a
key signs what it publishes of these and drops, counted, what arrives unsigned or signed
under another key; a node without one signs nothing and takes everything, as before.

Signed: the gs_interfaces messages FrameAck, TrackedFrame, LoopClosure and MapUpdate (their
last field, `uint8[32] auth_tag`, holds the tag of every byte before it) and the rig
calibration (std_msgs/String: the YAML text ends with a `# rigsplat-auth:` comment line).
Not signed: sensor input (images, camera_info, joint states, /tf_static, RigFrame), which a
driver outside the suite publishes. What it does not stop: a peer that has the key (it is in
the environment of every process of the run's user), or one replaying a signed message as
it was (an acknowledgement, a frame or a loop closure again is refused or changes nothing).
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from typing import Mapping

KEY_ENV = "RIGSPLAT_AUTH_KEY"
KEY_BYTES = 32
TAG_BYTES = 32
TEXT_MARK = "\n# rigsplat-auth: "
SIGNED_TYPES = ("gs_interfaces/msg/FrameAck", "gs_interfaces/msg/TrackedFrame", "gs_interfaces/msg/LoopClosure",
                "gs_interfaces/msg/MapUpdate")
CALIBRATION = "rig calibration"          # what a signed text says it is


class AuthKeyError(ValueError):
    """RIGSPLAT_AUTH_KEY is set but is not a key."""


def new_key() -> str:
    return secrets.token_hex(KEY_BYTES)


class Authenticator:
    def __init__(self, key: bytes | None = None):
        if key is not None and len(key) != KEY_BYTES:
            raise AuthKeyError(f"an authentication key has {KEY_BYTES} bytes, got {len(key)}")
        self._key = key

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] = os.environ) -> "Authenticator":
        text = environ.get(KEY_ENV, "").strip()
        if not text:
            return cls(None)
        try:
            key = bytes.fromhex(text)
        except ValueError:
            key = b""
        if len(key) != KEY_BYTES:
            raise AuthKeyError(f"{KEY_ENV} must be {2 * KEY_BYTES} hex digits (a key from `rigsplat launch` or "
                               f"`python -c 'import secrets; print(secrets.token_hex(32))'`), got {len(text)} "
                               f"characters")
        return cls(key)

    @property
    def enabled(self) -> bool:
        return self._key is not None

    def _tag(self, kind: str, *parts: bytes | memoryview) -> bytes:
        mac = hmac.new(self._key, kind.encode() + b"\0", hashlib.sha256)
        for part in parts:
            mac.update(part)
        return mac.digest()

    def _message_tag(self, msg_type: str, data: bytes, end: int) -> bytes:
        # The CDR encapsulation's options (bytes 2-3) are left out: a middleware may count
        # the padding it appends there.
        view = memoryview(data)
        return self._tag(msg_type, view[:2], view[4:end - TAG_BYTES])

    def sign(self, msg_type: str, data: bytes) -> bytes:
        """A serialized message of a SIGNED_TYPES type with its auth_tag (its last TAG_BYTES
        bytes, as serialized here) set; unchanged without a key."""
        if not self.enabled:
            return data
        self._check_type(msg_type)
        if len(data) < 4 + TAG_BYTES:
            raise ValueError(f"{len(data)} bytes cannot be a {msg_type}")
        return data[:len(data) - TAG_BYTES] + self._message_tag(msg_type, data, len(data))

    def verify(self, msg_type: str, data: bytes) -> bool:
        """True for a message signed under this key (any message, without a key).

        Fast DDS pads a serialized message to a multiple of 4 bytes with zeros after the last
        field (here, after the tag), without saying so in the encapsulation options: the tag
        ends where the zeros begin, or (one tag in 256 ends in a zero byte) up to 3 bytes later."""
        if not self.enabled:
            return True
        self._check_type(msg_type)
        size = len(data)
        end = size
        while end > size - 3 and end > 0 and data[end - 1] == 0:
            end -= 1
        for candidate in range(end, size + 1):
            if candidate >= 4 + TAG_BYTES and hmac.compare_digest(
                    bytes(data[candidate - TAG_BYTES:candidate]), self._message_tag(msg_type, data, candidate)):
                return True
        return False

    def sign_text(self, text: str, kind: str = CALIBRATION) -> str:
        """The text with its tag as a last comment line (YAML ignores it); unchanged without a key."""
        if not self.enabled:
            return text
        text = strip_text_tag(text)
        return f"{text}{TEXT_MARK}{self._tag(kind, text.encode()).hex()}\n"

    def verify_text(self, text: str, kind: str = CALIBRATION) -> bool:
        if not self.enabled:
            return True
        body, mark, tag = text.rstrip("\n").rpartition(TEXT_MARK)
        if not mark:
            return False
        try:
            return hmac.compare_digest(bytes.fromhex(tag.strip()), self._tag(kind, body.encode()))
        except ValueError:
            return False

    @staticmethod
    def _check_type(msg_type: str) -> None:
        if msg_type not in SIGNED_TYPES:
            raise ValueError(f"{msg_type} has no auth_tag field (signed types: {', '.join(SIGNED_TYPES)})")


def strip_text_tag(text: str) -> str:
    """A signed text without its tag line (a text re-signed under another key: a replayed bag's)."""
    body, mark, _ = text.rstrip("\n").rpartition(TEXT_MARK)
    return body if mark else text
