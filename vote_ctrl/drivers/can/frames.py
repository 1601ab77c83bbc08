"""Frame values shared by the CAN codecs.

The codecs are pure: they take and return ints and bytes, never ``can.Message`` objects, so they
can be used by a driver, a bus emulator and tests alike. All ids are standard 11-bit ids
(0..0x7FF); payloads are classic CAN (at most 8 bytes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

MAX_STANDARD_ID = 0x7FF
"""Largest 11-bit (standard) arbitration id."""

MAX_DATA_LEN = 8
"""Largest classic-CAN payload, bytes."""

ByteData: TypeAlias = bytes | bytearray | memoryview
"""A payload as decoders accept it (python-can's ``Message.data`` is a ``bytearray``)."""


class CodecError(ValueError):
    """A value cannot be encoded, or bytes do not decode under the expected layout."""


@dataclass(frozen=True)
class Frame:
    """One classic CAN frame with a standard id.

    Attributes:
        arbitration_id: 11-bit id, 0..0x7FF.
        data: payload, 0..8 bytes (a ``bytearray`` or other buffer is copied to ``bytes``).

    Raises:
        CodecError: id out of range or payload longer than 8 bytes.
    """

    arbitration_id: int
    data: bytes

    def __post_init__(self) -> None:
        if isinstance(self.arbitration_id, bool) or not isinstance(self.arbitration_id, int):
            raise CodecError(f"arbitration id must be an int, got {self.arbitration_id!r}")
        if not 0 <= self.arbitration_id <= MAX_STANDARD_ID:
            raise CodecError(f"arbitration id 0x{self.arbitration_id:X} is not an 11-bit id")
        if not isinstance(self.data, bytes):
            object.__setattr__(self, "data", bytes(self.data))
        if len(self.data) > MAX_DATA_LEN:
            raise CodecError(f"payload of {len(self.data)} bytes exceeds {MAX_DATA_LEN}")


@dataclass(frozen=True)
class Garbage:
    """A frame under a known id whose payload does not decode (a dispatcher's outcome).

    Dispatchers never raise on bad input; they return this so callers can count bad frames.

    Attributes:
        arbitration_id: the frame's id.
        data: the raw payload.
        reason: why it did not decode (the CodecError message).
    """

    arbitration_id: int
    data: bytes
    reason: str


def require_len(data: ByteData, expected: int, what: str) -> None:
    """Raise :class:`CodecError` unless ``len(data) == expected``."""
    if len(data) != expected:
        raise CodecError(f"{what}: expected {expected} bytes, got {len(data)}")
