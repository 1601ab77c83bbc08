"""Wire time of a DYNAMIXEL servo tick: how many bytes one Sync Write and one Sync Read of the
servos put on the half-duplex bus, and the highest tick rate the baud rate allows.

8N1 framing: 10 bits a byte (10 us at 1 Mbit/s). Packet sizes (no byte stuffing):
Sync Write 14 + n (1 + L); Sync Read request 14 + n; its replies n (11 + L) (Fast Sync Read:
one reply of 8 + n (L + 4)). Each reply waits the servo's Return Delay Time first (once for a
Fast Sync Read). Servo processing and USB latency are not on the wire and not counted.
"""

from __future__ import annotations

from dataclasses import dataclass

BITS_PER_BYTE = 10


def sync_write_bytes(n_servos: int, length: int) -> int:
    """Bytes of a Sync Write of ``length`` bytes to ``n_servos``."""
    return 14 + n_servos * (1 + length)


def sync_read_bytes(n_servos: int, length: int, *, fast: bool) -> tuple[int, int]:
    """(request, replies) bytes of a Sync Read of ``length`` bytes from ``n_servos``."""
    replies = 8 + n_servos * (length + 4) if fast else n_servos * (11 + length)
    return 14 + n_servos, replies


@dataclass(frozen=True)
class TickShape:
    """What one servo tick moves: the writes (n servos, bytes each) and the read.

    Attributes:
        writes: (servos, bytes per servo) of each Sync Write in the tick.
        read_servos, read_length: the Sync Read's servos and bytes per servo.
        fast: Fast Sync Read.
        return_delay_us: every servo's Return Delay Time, us.
    """

    writes: tuple[tuple[int, int], ...]
    read_servos: int
    read_length: int
    fast: bool
    return_delay_us: float = 0.0

    @property
    def n_bytes(self) -> int:
        request, replies = sync_read_bytes(self.read_servos, self.read_length, fast=self.fast)
        return sum(sync_write_bytes(n, ln) for n, ln in self.writes) + request + replies

    def cycle_s(self, baud: int) -> float:
        """Wire time of one tick at ``baud`` bit/s, the Return Delay Times included, s."""
        delays = 1 if self.fast else self.read_servos
        return self.n_bytes * BITS_PER_BYTE / baud + delays * self.return_delay_us * 1e-6

    def max_rate_hz(self, baud: int) -> float:
        """The wire limit: ticks per second with the bus never idle."""
        return 1.0 / self.cycle_s(baud)

    def load(self, rate_hz: float, baud: int) -> float:
        """Fraction of the bus's time ``rate_hz`` ticks a second take."""
        return rate_hz * self.cycle_s(baud)
