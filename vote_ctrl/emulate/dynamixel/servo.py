"""One emulated DYNAMIXEL X-series servo: its control table and the rules of access to it.

The table is the servo's bytes (EEPROM 0..63, RAM from 64), little-endian as on the wire. What
a host's read or write gets (a :class:`ResultError` code; a write applies only when the whole
of it is allowed):

- addresses outside the table, read-only entries, entries the model lacks (the XL has no
  Current Limit and Goal Current): Access Error;
- EEPROM and the Indirect Addresses while Torque Enable is 1, EEPROM through the Secondary ID:
  Access Error;
- a write covering part of an entry: Data Length Error; a value outside the entry's range
  (:mod:`vote_ctrl.drivers.dynamixel.table`): Data Range Error; a goal beyond its limit
  (Position Limits in Position mode, Velocity, PWM and Current Limit): Data Limit Error;
- Indirect Data k reads and writes the byte at the address that Indirect Address k holds.

State beyond the bytes: a hardware error (Hardware Error Status, only for the causes enabled in
Shutdown) turns torque off and puts the Alert bit on every status until :meth:`Servo.reboot`;
the Bus Watchdog trips when, with torque on, no packet addressed to the servo came for its
value x 20 ms (the register then reads -1 and goal writes get Data Range Error until 0 is
written). The live entries (present position, current, ...) are the arm's to write
(:meth:`Servo.poke`, :mod:`vote_ctrl.emulate.dynamixel.arm`).
"""

from __future__ import annotations

import struct

from vote_ctrl.drivers.dynamixel.protocol import ALERT, ResultError
from vote_ctrl.drivers.dynamixel.table import (
    BY_NAME,
    DRIVE_REVERSE,
    ENTRIES,
    INDIRECT_ADDRESS,
    INDIRECT_DATA,
    MODE_CURRENT_POSITION,
    MODE_EXTENDED_POSITION,
    MODE_POSITION,
    N_INDIRECT,
    TABLE_SIZE,
    Entry,
)
from vote_ctrl.robot.servos import ServoSpec

WATCHDOG_UNIT_S = 0.020
"""One Bus Watchdog unit, s."""
RETURN_DELAY_UNIT_S = 2e-6
"""One Return Delay Time unit, s."""
POSITION_MODES = (MODE_POSITION, MODE_EXTENDED_POSITION, MODE_CURRENT_POSITION)
GOALS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")
"""The entries a tripped Bus Watchdog turns read-only."""
MOTION = (*GOALS, "profile_acceleration", "profile_velocity", "torque_enable", "operating_mode")
"""Writes that start a new motion (the arm restarts its profile)."""
_CURRENT_ONLY = ("current_limit", "goal_current")
"""Entries only a model with current sensing (XM) has."""
_GAINS = (
    "velocity_i_gain",
    "velocity_p_gain",
    "position_d_gain",
    "position_i_gain",
    "position_p_gain",
    "feedforward_2nd_gain",
    "feedforward_1st_gain",
)

ENTRY_AT: tuple[Entry | None, ...] = tuple(
    next((e for e in ENTRIES if e.address <= a < e.address + e.size), None)
    for a in range(TABLE_SIZE)
)
"""The entry each table byte belongs to (None: a reserved byte, reads 0)."""

Code = int


def _packing(e: Entry) -> tuple[str, int, int, int]:
    bits = 8 * e.size
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if e.signed else (0, (1 << bits) - 1)
    fmt = {1: "b", 2: "h", 4: "i"}[e.size]
    return "<" + (fmt if e.signed else fmt.upper()), e.address, lo, hi


_PACK = {e.name: _packing(e) for e in ENTRIES}
"""Entry name -> (struct format, address, lowest, highest value its size holds)."""
"""A :class:`ResultError` value."""


class Servo:
    """One servo's table and state (not thread-safe: the emulator holds one lock for all).

    Args:
        spec: the servo's place on the robot (its ID and model).
        baud_code: the Baud Rate register at power-up (the bus's rate).
        firmware: the Firmware Version register (Fast Sync Read needs 45 or later).
    """

    def __init__(self, spec: ServoSpec, *, baud_code: int, firmware: int = 46) -> None:
        self.spec = spec
        self.model = spec.model
        self.firmware = firmware
        self.table = bytearray(TABLE_SIZE)
        for e in ENTRIES:
            self.poke(e.name, e.initial(self.model))
        self.poke("firmware_version", firmware)
        self.poke("id", spec.dxl_id)
        self.poke("baud_rate", baud_code)
        self.goal_seq = 0
        """Counts the writes that change the motion (:data:`MOTION`, reboots, trips)."""
        self.dirty = True
        """Something changed that the live entries depend on (the arm clears it)."""
        self.watchdog_tripped = False
        self.last_heard_s = 0.0
        self.registered: tuple[int, bytes] | None = None
        self.sensor_faults: dict[str, int] = {}
        """Live entries a fault holds at a value (Present Temperature, ...) until reboot."""

    # -- raw access ---------------------------------------------------------------------------

    def read(self, name: str) -> int:
        """Entry ``name``'s value (signed where the entry is)."""
        fmt, address, _, _ = _PACK[name]
        return int(struct.unpack_from(fmt, self.table, address)[0])

    def poke(self, name: str, value: int) -> None:
        """Set entry ``name`` whatever its access (clamped to what its size holds)."""
        fmt, address, lo, hi = _PACK[name]
        struct.pack_into(fmt, self.table, address, min(max(int(value), lo), hi))

    # -- what the host sees ---------------------------------------------------------------------

    @property
    def dxl_id(self) -> int:
        return self.table[7]

    @property
    def secondary_id(self) -> int | None:
        """The Secondary ID, None when off (253 and above)."""
        sid = self.table[12]
        return sid if sid <= 252 else None

    @property
    def baud_code(self) -> int:
        return self.table[8]

    @property
    def torque_on(self) -> bool:
        return self.table[64] == 1

    @property
    def mode(self) -> int:
        return self.table[11]

    @property
    def drive_sign(self) -> int:
        """-1 when the Drive Mode reverse bit is set (positions count the other way), else 1."""
        return -1 if self.table[10] & DRIVE_REVERSE else 1

    @property
    def mount_sign(self) -> int:
        """-1 when the servo is mounted reversed on its joint (robot.toml), else 1."""
        return -1 if self.spec.reverse else 1

    @property
    def status_return_level(self) -> int:
        return self.table[68]

    @property
    def return_delay_s(self) -> float:
        return self.table[9] * RETURN_DELAY_UNIT_S

    @property
    def hardware_error(self) -> int:
        return self.table[70]

    def error_byte(self, code: Code = ResultError.NONE) -> int:
        """A status packet's error byte: ``code``, plus Alert while a hardware error is set."""
        return int(code) | (ALERT if self.hardware_error else 0)

    def read_bytes(self, address: int, length: int) -> tuple[Code, bytes]:
        """Read ``length`` bytes at ``address``: (result, data); no data unless the result is
        NONE. Reserved bytes read 0."""
        if length < 1:
            return ResultError.DATA_LENGTH, b""
        if address < 0 or address + length > TABLE_SIZE:
            return ResultError.ACCESS, b""
        data = bytearray(self.table[address : address + length])
        lo = max(address, INDIRECT_DATA)
        hi = min(address + length, INDIRECT_DATA + N_INDIRECT)
        for a in range(lo, hi):
            target = self._indirect_target(a - INDIRECT_DATA)
            data[a - address] = self.table[target] if target is not None else 0
        return ResultError.NONE, bytes(data)

    def write_bytes(
        self, address: int, data: bytes, *, secondary: bool = False, dry_run: bool = False
    ) -> Code:
        """Write ``data`` at ``address`` (through the Secondary ID when ``secondary``); the
        result. Nothing is written unless it is NONE (nor at all with ``dry_run``)."""
        n = len(data)
        if n == 0:
            return ResultError.DATA_LENGTH
        if address < 0 or address + n > TABLE_SIZE:
            return ResultError.ACCESS
        new: dict[int, int] = {}
        direct: set[Entry] = set()
        for i, b in enumerate(data):
            a = address + i
            if INDIRECT_DATA <= a < INDIRECT_DATA + N_INDIRECT:
                target = self._indirect_target(a - INDIRECT_DATA)
                if target is not None:
                    new[target] = b
                continue
            e = ENTRY_AT[a]
            if e is not None:
                direct.add(e)
                new[a] = b
        for e in direct:
            if e.address < address or e.address + e.size > address + n:
                return ResultError.DATA_LENGTH
        touched = sorted(
            {e for a in new if (e := ENTRY_AT[a]) is not None}, key=lambda e: e.address
        )
        if not touched:
            return ResultError.ACCESS
        values: dict[str, int] = {}
        for e in touched:
            raw = bytearray(self.table[e.address : e.address + e.size])
            for k in range(e.size):
                if e.address + k in new:
                    raw[k] = new[e.address + k]
            values[e.name] = int.from_bytes(raw, "little", signed=e.signed)
        for e in touched:
            code = self._check(e, values[e.name], values, secondary)
            if code:
                return code
        if not dry_run:
            self._apply(values)
        return ResultError.NONE

    def _indirect_target(self, k: int) -> int | None:
        """The table address Indirect Data ``k`` stands for (None: outside this table, or
        another indirect datum)."""
        a = INDIRECT_ADDRESS + 2 * k
        target = self.table[a] | self.table[a + 1] << 8
        if target >= TABLE_SIZE or INDIRECT_DATA <= target < INDIRECT_DATA + N_INDIRECT:
            return None
        return target

    def _check(self, e: Entry, v: int, values: dict[str, int], secondary: bool) -> Code:
        if not e.writable or (e.name in _CURRENT_ONLY and not self.model.has_current):
            return ResultError.ACCESS
        if e.needs_torque_off and self.torque_on:
            return ResultError.ACCESS
        if secondary and e.eeprom:
            return ResultError.ACCESS
        if (e.lo, e.hi) != (0, 0) and not e.lo <= v <= e.hi:
            return ResultError.DATA_RANGE
        if self.watchdog_tripped and (e.name in GOALS or (e.name == "bus_watchdog" and v != 0)):
            return ResultError.DATA_RANGE

        def now(name: str) -> int:
            return values[name] if name in values else self.read(name)

        if (
            e.name == "goal_position"
            and now("operating_mode") == MODE_POSITION
            and not now("min_position_limit") <= v <= now("max_position_limit")
        ):
            return ResultError.DATA_LIMIT
        limit = {"goal_pwm": "pwm_limit", "goal_velocity": "velocity_limit"}.get(e.name)
        if e.name == "goal_current":
            limit = "current_limit"
        if limit is not None and abs(v) > now(limit):
            return ResultError.DATA_LIMIT
        return ResultError.NONE

    def _apply(self, values: dict[str, int]) -> None:
        for name, v in values.items():
            if name == "torque_enable":
                self._set_torque(v == 1)
            elif name == "bus_watchdog" and self.watchdog_tripped:
                self.watchdog_tripped = False
                self.poke(name, 0)
            elif name == "operating_mode" and v != self.mode:
                self.poke(name, v)
                self._mode_changed()
            else:
                self.poke(name, v)
        if any(name in MOTION for name in values):
            self.goal_seq += 1
        self.dirty = True

    def _set_torque(self, on: bool) -> None:
        if on and self.hardware_error:
            return  # only a reboot restores torque
        if on and not self.torque_on and self.mode in POSITION_MODES:
            self.poke("goal_position", self.read("present_position"))
        self.poke("torque_enable", int(on))

    def _mode_changed(self) -> None:
        """A new Operating Mode: gains to their defaults, no profile, Goal PWM and Current at
        their limits."""
        for name in _GAINS:
            self.poke(name, BY_NAME[name].initial(self.model))
        self.poke("profile_velocity", 0)
        self.poke("profile_acceleration", 0)
        self.poke("goal_pwm", self.read("pwm_limit"))
        if self.model.has_current:
            self.poke("goal_current", self.read("current_limit"))

    # -- Reg Write / Action ---------------------------------------------------------------------

    def register(self, address: int, data: bytes) -> Code:
        """Reg Write: check the write now, hold it until :meth:`action`."""
        code = self.write_bytes(address, data, dry_run=True)
        if code == ResultError.NONE:
            self.registered = (address, bytes(data))
            self.poke("registered_instruction", 1)
        return code

    def action(self) -> Code:
        """Action: apply the registered write (nothing when none is)."""
        if self.registered is None:
            return ResultError.NONE
        address, data = self.registered
        self.registered = None
        self.poke("registered_instruction", 0)
        return self.write_bytes(address, data)

    # -- hardware errors, watchdog, reboot ------------------------------------------------------

    def trip(self, bits: int) -> bool:
        """A hardware error of causes ``bits`` (HW_*): recorded where Shutdown enables it, then
        torque off; whether it was."""
        bits &= self.read("shutdown")
        if not bits:
            return False
        self.poke("hardware_error_status", self.hardware_error | bits)
        self.poke("torque_enable", 0)
        self.goal_seq += 1
        self.dirty = True
        return True

    def heard(self, now_s: float) -> None:
        """An instruction packet addressed to this servo arrived at ``now_s`` (s)."""
        self.last_heard_s = now_s

    def watchdog_due(self, now_s: float) -> bool:
        """The Bus Watchdog expires at ``now_s``: torque on, armed, and silence for longer
        than its value x 20 ms."""
        wd = self.read("bus_watchdog")
        return (
            not self.watchdog_tripped
            and self.torque_on
            and wd > 0
            and now_s - self.last_heard_s > wd * WATCHDOG_UNIT_S
        )

    def trip_watchdog(self) -> None:
        """The Bus Watchdog fires: the servo stops; the register reads -1."""
        self.watchdog_tripped = True
        self.poke("bus_watchdog", -1)
        self.goal_seq += 1
        self.dirty = True

    def reboot(self) -> None:
        """RAM back to its initial values (torque off, errors and watchdog cleared); EEPROM
        keeps what was written."""
        for e in ENTRIES:
            if not e.eeprom:
                self.poke(e.name, e.initial(self.model))
        self.watchdog_tripped = False
        self.registered = None
        self.sensor_faults.clear()
        self.goal_seq += 1
        self.dirty = True

    def factory_reset(self, keep: int) -> None:
        """Factory Reset: EEPROM to the factory values (ID 1, 57600 baud), keeping the ID
        (``keep`` 0x01) or the ID and Baud Rate (0x02); then a reboot."""
        dxl_id, baud = self.dxl_id, self.baud_code
        for e in ENTRIES:
            if e.eeprom and e.writable:
                self.poke(e.name, e.initial(self.model))
        if keep in (0x01, 0x02):
            self.poke("id", dxl_id)
        if keep == 0x02:
            self.poke("baud_rate", baud)
        self.reboot()
