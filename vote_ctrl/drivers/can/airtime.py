"""Time on the wire: how long a CAN frame occupies the bus, and what rate a bus can carry.

A bus is a physical limit: every frame takes its bits' time at the bit rate, one frame at a
time. The figures are the nominal frame lengths of ISO 11898-1 for standard 11-bit ids,
before bit stuffing (stuffing adds up to about 20 % in the worst case, which is why a bus is
not loaded past ``[can] max_bus_load``, 0.9 by default):

- classic: SOF 1 + id 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 8n + CRC 15 + CRC delimiter 1
  + ACK 2 + EOF 7 + intermission 3 = 47 + 8n bits (111 bits for 8 bytes: at 1 Mbit/s about
  9,000 frames/s, so 8 motors in request/response, 16 frames a cycle, top out near 560 Hz);
- CAN FD with bit-rate switching: the arbitration phase (SOF, id, RRS, IDE, FDF, res, BRS:
  17 bits) and the tail (CRC delimiter, ACK, ACK delimiter, EOF, intermission: 13 bits) at
  the nominal rate; the data phase (ESI 1, DLC 4, data 8n, stuff count 4, CRC 17 with its
  ~6 fixed stuff bits) at the data rate. Without BRS the whole frame goes at the nominal rate.

Units: seconds, bits per second, Hz.
"""

from __future__ import annotations

import math

CLASSIC_OVERHEAD_BITS = 47
FD_NOMINAL_BITS = 17 + 13
FD_DATA_OVERHEAD_BITS = 1 + 4 + 4 + 17 + 6
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def frame_bits(n_bytes: int) -> int:
    """Bits of a classic frame with ``n_bytes`` (0..8) of data, before stuffing."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 bytes, got {n_bytes}")
    return CLASSIC_OVERHEAD_BITS + 8 * n_bytes


def frame_time_s(
    n_bytes: int, bitrate: float, *, fd: bool = False, data_bitrate: float = 0.0
) -> float:
    """Seconds one frame of ``n_bytes`` occupies the bus.

    Args:
        n_bytes: payload length; CAN FD rounds it up to the next valid FD length.
        bitrate: nominal (arbitration) bit rate, bit/s.
        fd: a CAN FD frame (with bit-rate switching when ``data_bitrate`` > ``bitrate``).
        data_bitrate: the FD data-phase bit rate, bit/s.
    """
    if bitrate <= 0:
        raise ValueError(f"bitrate must be > 0, got {bitrate}")
    if not fd:
        return frame_bits(n_bytes) / bitrate
    length = next((n for n in _FD_LENGTHS if n >= n_bytes), None)
    if length is None:
        raise ValueError(f"a CAN FD frame carries 0..64 bytes, got {n_bytes}")
    data_bits = FD_DATA_OVERHEAD_BITS + 8 * length
    rate = max(data_bitrate, bitrate)
    return FD_NOMINAL_BITS / bitrate + data_bits / rate


def cycle_time_s(
    frames: int, n_bytes: int, bitrate: float, *, fd: bool = False, data_bitrate: float = 0.0
) -> float:
    """Seconds ``frames`` frames of ``n_bytes`` each occupy the bus, back to back."""
    return frames * frame_time_s(n_bytes, bitrate, fd=fd, data_bitrate=data_bitrate)


def bus_load(
    rate_hz: float,
    frames: int,
    n_bytes: int,
    bitrate: float,
    *,
    fd: bool = False,
    data_bitrate: float = 0.0,
) -> float:
    """Fraction of the bus's time taken by ``frames`` frames per cycle at ``rate_hz``."""
    return rate_hz * cycle_time_s(frames, n_bytes, bitrate, fd=fd, data_bitrate=data_bitrate)


def max_rate_hz(
    frames: int,
    n_bytes: int,
    bitrate: float,
    *,
    fd: bool = False,
    data_bitrate: float = 0.0,
    max_load: float = 1.0,
) -> float:
    """The highest cycle rate (Hz) at which ``frames`` frames per cycle keep the bus load at or
    below ``max_load``."""
    cycle = cycle_time_s(frames, n_bytes, bitrate, fd=fd, data_bitrate=data_bitrate)
    return math.inf if cycle == 0 else max_load / cycle
