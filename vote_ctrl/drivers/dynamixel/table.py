"""The control table of the X-series servos on the WidowX 250 (XM430-W350, XL430-W250).

Addresses, sizes (bytes, little-endian, signed where the quantity is), access, initial values
and the ranges a servo accepts. EEPROM (addresses 0..63) is writable only with torque off; a
write there with torque on gets an Access Error. Units of the raw values: position 4096
ticks/rev (2048 = centre), velocity 0.229 rev/min, current 2.69 mA (XM; the XL reports load in
0.1 %), PWM 0.113 %, voltage 0.1 V, Return Delay Time 2 us, Bus Watchdog 20 ms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vote_ctrl.robot.servos import MODELS, Model

TICKS_PER_REV = 4096
CENTRE_TICK = 2048
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_REV
VELOCITY_UNIT_RAD_S = 0.229 * 2.0 * math.pi / 60.0
"""One Present/Goal Velocity unit (0.229 rev/min) in rad/s."""
CURRENT_UNIT_A = 2.69e-3
PWM_MAX = 885
"""Goal PWM's full scale (885 = 100 %)."""


MODEL_BY_NUMBER = {m.number: m for m in MODELS.values()}


@dataclass(frozen=True)
class Entry:
    """One control-table item."""

    name: str
    address: int
    size: int
    writable: bool
    init: int | tuple[int, int] = 0
    """Initial value, or (XM, XL) where the models differ."""
    lo: int = 0
    hi: int = 0
    """Accepted range of a write (lo == hi == 0: any value of the size)."""
    signed: bool = False

    @property
    def eeprom(self) -> bool:
        return self.address < 64

    @property
    def needs_torque_off(self) -> bool:
        """Writable only with Torque Enable 0 (EEPROM and the indirect addresses)."""
        return self.eeprom or INDIRECT_ADDRESS <= self.address < INDIRECT_ADDRESS + 2 * N_INDIRECT

    def initial(self, model: Model) -> int:
        if isinstance(self.init, tuple):
            return self.init[0] if model.has_current else self.init[1]
        return self.init


ENTRIES: tuple[Entry, ...] = (
    Entry("model_number", 0, 2, False, (1020, 1060)),
    Entry("model_information", 2, 4, False),
    Entry("firmware_version", 6, 1, False, 46),
    Entry("id", 7, 1, True, 1, 0, 252),
    Entry("baud_rate", 8, 1, True, 1, 0, 7),
    Entry("return_delay_time", 9, 1, True, 250, 0, 254),
    Entry("drive_mode", 10, 1, True, 0, 0, 13),
    Entry("operating_mode", 11, 1, True, 3, 0, 16),
    Entry("secondary_id", 12, 1, True, 255, 0, 255),
    Entry("protocol_type", 13, 1, True, 2, 1, 2),
    Entry("homing_offset", 20, 4, True, 0, -1_044_479, 1_044_479, True),
    Entry("moving_threshold", 24, 4, True, 10, 0, 1023),
    Entry("temperature_limit", 31, 1, True, (80, 72), 0, 100),
    Entry("max_voltage_limit", 32, 2, True, (160, 140), 60, 160),
    Entry("min_voltage_limit", 34, 2, True, (95, 60), 60, 160),
    Entry("pwm_limit", 36, 2, True, 885, 0, 885),
    Entry("current_limit", 38, 2, True, (1193, 0), 0, 1193),
    Entry("velocity_limit", 44, 4, True, (200, 265), 0, 1023),
    Entry("max_position_limit", 48, 4, True, 4095, 0, 4095),
    Entry("min_position_limit", 52, 4, True, 0, 0, 4095),
    Entry("shutdown", 63, 1, True, 52, 0, 255),
    Entry("torque_enable", 64, 1, True, 0, 0, 1),
    Entry("led", 65, 1, True, 0, 0, 1),
    Entry("status_return_level", 68, 1, True, 2, 0, 2),
    Entry("registered_instruction", 69, 1, False),
    Entry("hardware_error_status", 70, 1, False),
    Entry("velocity_i_gain", 76, 2, True, (1920, 1000), 0, 16383),
    Entry("velocity_p_gain", 78, 2, True, 100, 0, 16383),
    Entry("position_d_gain", 80, 2, True, (0, 4000), 0, 16383),
    Entry("position_i_gain", 82, 2, True, 0, 0, 16383),
    Entry("position_p_gain", 84, 2, True, (800, 640), 0, 16383),
    Entry("feedforward_2nd_gain", 88, 2, True, 0, 0, 16383),
    Entry("feedforward_1st_gain", 90, 2, True, 0, 0, 16383),
    Entry("bus_watchdog", 98, 1, True, 0, 0, 127, True),
    Entry("goal_pwm", 100, 2, True, 0, -885, 885, True),
    Entry("goal_current", 102, 2, True, 0, -1193, 1193, True),
    Entry("goal_velocity", 104, 4, True, 0, -1023, 1023, True),
    Entry("profile_acceleration", 108, 4, True, 0, 0, 32767),
    Entry("profile_velocity", 112, 4, True, 0, 0, 32767),
    Entry("goal_position", 116, 4, True, 0, -1_048_575, 1_048_575, True),
    Entry("realtime_tick", 120, 2, False),
    Entry("moving", 122, 1, False),
    Entry("moving_status", 123, 1, False),
    Entry("present_pwm", 124, 2, False, 0, 0, 0, True),
    Entry("present_current", 126, 2, False, 0, 0, 0, True),
    Entry("present_velocity", 128, 4, False, 0, 0, 0, True),
    Entry("present_position", 132, 4, False, 0, 0, 0, True),
    Entry("velocity_trajectory", 136, 4, False, 0, 0, 0, True),
    Entry("position_trajectory", 140, 4, False, 0, 0, 0, True),
    Entry("present_input_voltage", 144, 2, False, 120),
    Entry("present_temperature", 146, 1, False, 30),
    *(
        Entry(f"indirect_address_{k + 1}", 168 + 2 * k, 2, True, 224 + k, 64, 661)
        for k in range(20)
    ),
    *(Entry(f"indirect_data_{k + 1}", 224 + k, 1, True) for k in range(20)),
)
INDIRECT_ADDRESS = 168
"""Indirect Address 1 (2 bytes each, 20 of them): the table address Indirect Data k stands for."""
INDIRECT_DATA = 224
"""Indirect Data 1 (1 byte each): reads and writes go to the address its Indirect Address holds."""
N_INDIRECT = 20
TABLE_SIZE = 244
BY_NAME: dict[str, Entry] = {e.name: e for e in ENTRIES}
BY_ADDRESS: dict[int, Entry] = {e.address: e for e in ENTRIES}


def addr(name: str) -> int:
    """The address of entry ``name``."""
    return BY_NAME[name].address


# Hardware Error Status / Shutdown bits
HW_INPUT_VOLTAGE = 0x01
HW_OVERHEATING = 0x04
HW_ENCODER = 0x08
HW_ELECTRICAL_SHOCK = 0x10
HW_OVERLOAD = 0x20
HW_ERROR_WORDS = {
    HW_INPUT_VOLTAGE: "input voltage",
    HW_OVERHEATING: "overheating",
    HW_ENCODER: "motor encoder",
    HW_ELECTRICAL_SHOCK: "electrical shock",
    HW_OVERLOAD: "overload",
}


def describe_hardware_error(bits: int) -> str:
    """Words for a Hardware Error Status value."""
    words = [w for b, w in HW_ERROR_WORDS.items() if bits & b]
    return " + ".join(words) or "none"


# Operating modes and Drive Mode bits
MODE_CURRENT = 0
MODE_VELOCITY = 1
MODE_POSITION = 3
MODE_EXTENDED_POSITION = 4
MODE_CURRENT_POSITION = 5
MODE_PWM = 16
DRIVE_REVERSE = 0x01
DRIVE_TIME_PROFILE = 0x04

BAUD_CODES = {
    9600: 0,
    57600: 1,
    115200: 2,
    1_000_000: 3,
    2_000_000: 4,
    3_000_000: 5,
    4_000_000: 6,
    4_500_000: 7,
}
BAUD_BY_CODE = {v: k for k, v in BAUD_CODES.items()}


def rad_to_tick(rad: float) -> int:
    """Joint angle (rad, 0 = centre) to a position value (ticks)."""
    return CENTRE_TICK + round(rad / RAD_PER_TICK)


def tick_to_rad(tick: int) -> float:
    """Position value (ticks) to a joint angle (rad, 0 = centre)."""
    return (tick - CENTRE_TICK) * RAD_PER_TICK
