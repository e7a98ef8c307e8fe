"""What a VL53L0X measurement means on the network, in one place for the simulator
(sim/proximity_model.py) and the hardware driver (drivers/proximity.py): its RangeStatus,
after the ST API, and the reading of `sensor/proximity` (docs/protocol.md, Keys)."""

from __future__ import annotations

from tendril.config import Sensors

STATUS_VALID = 0
"""VL53L0X RangeStatus (the codes of RangeStatus in the API user manual UM2039): the range
is valid."""
STATUS_SIGMA_FAIL = 1
"""RangeStatus: the estimated standard deviation of the range is above its limit."""
STATUS_SIGNAL_FAIL = 2
"""RangeStatus: the return signal is below its limit."""
STATUS_MIN_RANGE_FAIL = 3
"""RangeStatus: the target is nearer than the minimum range."""
STATUS_PHASE_FAIL = 4
"""RangeStatus: phase out of the valid window, the device's report for no target."""
STATUS_HARDWARE_FAIL = 5
"""RangeStatus: the device's VCSEL or PLL self-checks failed."""
STATUS_NONE = 255
"""RangeStatus: no range was measured (the device status says nothing was updated)."""
STATUS_NO_TARGET = STATUS_PHASE_FAIL
"""The status of a reading that saw nothing within range."""
STATUS_READ_ERROR = -1
"""Not a device code: the driver could not read the sensor this time (an I2C error or
a measurement that did not come in time)."""

_DEVICE_RANGE_STATUS = {
    **dict.fromkeys((0, 5, 7, 12, 13, 14, 15), STATUS_NONE),
    **dict.fromkeys((1, 2, 3), STATUS_HARDWARE_FAIL),
    **dict.fromkeys((6, 9), STATUS_PHASE_FAIL),
    **dict.fromkeys((8, 10), STATUS_MIN_RANGE_FAIL),
    4: STATUS_SIGNAL_FAIL,
    11: STATUS_VALID,
}
"""Device range status (0-15) to RangeStatus, as VL53L0X_get_pal_range_status maps it."""


def range_status(device_status: int) -> int:
    """The RangeStatus of a device range status, `(RESULT_RANGE_STATUS & 0x78) >> 3` (bits
    6:3 of register 0x14; a raw measurement is a range in mm and this status), as the ST API
    maps it (VL53L0X_get_pal_range_status in its vl53l0x_api_core.c).

    The API's software limit checks (sigma estimate, signal reference clip, range
    ignore threshold) need more of the result registers and are not applied: a sigma
    failure never shows; the device's own signal-rate check does (status 4).
    """
    return _DEVICE_RANGE_STATUS[device_status & 0x0F]


def reading_from_device_mm(
    raw_mm: float, device_status: int, sensors: Sensors
) -> tuple[float | None, int]:
    """The reading of `sensor/proximity` (range in mm, or None; status) of one raw VL53L0X
    measurement with RangeStatus `device_status`.

    A nonzero RangeStatus passes through with no range; the no-target value
    (`sensors.no_target_mm`, 8190 on the device) and anything beyond
    `sensors.max_range_mm` become None with `STATUS_NO_TARGET`.
    """
    if device_status != STATUS_VALID:
        return None, device_status
    if raw_mm >= sensors.no_target_mm or raw_mm > sensors.max_range_mm:
        return None, STATUS_NO_TARGET
    return float(raw_mm), STATUS_VALID
