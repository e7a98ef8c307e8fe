"""The proximity driver: addressing, read errors, and the real process through a real
router, with the VL53L0X emulated at the smbus2 boundary (no I2C bus on this machine)."""

from __future__ import annotations

import itertools
import logging
import statistics
import subprocess
import time

import pytest
import smbus2

from drivers import vl53l0x as reg
from drivers.proximity import ProximityError, Ranging, answers, open_bus, place_sensors
from tendril import keys, ranging
from tendril.config import Sensors
from tests.conftest import Heard, python, wait_for
from tests.drivers.vl53l0x_emulator import EmulatedBus, EmulatedVL53L0X

ADDRESSES = (0x30, 0x31, 0x32)
LOG = logging.getLogger("test")
EMULATOR = "tests.drivers.vl53l0x_emulator"


def ranging_sensors(devices: list[EmulatedVL53L0X], cfg: Sensors) -> Ranging:
    bus = EmulatedBus(devices)
    sensors = [reg.VL53L0X(bus, d.address, f"sensor {i}") for i, d in enumerate(devices)]
    for sensor in sensors:
        sensor.init(cfg.timing_budget_s)
        sensor.start_continuous()
    return Ranging(sensors, cfg, LOG)


# -- addressing --------------------------------------------------------------------------


def test_xshut_released_one_at_a_time_moves_each_sensor_to_its_address() -> None:
    devices = [EmulatedVL53L0X(powered=i == 0) for i in range(3)]
    bus = EmulatedBus(devices)
    assert place_sensors(bus, ADDRESSES, LOG) == [True, False, False]
    devices[1].powered = True  # XSHUT 1 released
    assert place_sensors(bus, ADDRESSES, LOG) == [True, True, False]
    devices[2].powered = True
    assert place_sensors(bus, ADDRESSES, LOG) == [True, True, True]
    assert [d.address for d in devices] == list(ADDRESSES)
    # a restarted driver finds them where they are
    assert place_sensors(bus, ADDRESSES, LOG) == [True, True, True]


def test_sensors_released_together_leave_the_others_missing_not_collided() -> None:
    """Three at 0x29 take the one address write together; the driver then finds sensors 1
    and 2 missing (and says so) instead of ranging with three devices on one address."""
    devices = [EmulatedVL53L0X() for _ in range(3)]
    assert place_sensors(EmulatedBus(devices), ADDRESSES, LOG) == [True, False, False]


def test_another_device_at_an_address_is_named() -> None:
    other = EmulatedVL53L0X(address=0x31)
    other.registers[(0, reg.IDENTIFICATION_MODEL_ID)] = 0x12
    with pytest.raises(ProximityError, match="device at 0x31 has model id 0x12"):
        answers(EmulatedBus([other]), 0x31)


@pytest.mark.parametrize("addresses", [(0x30, 0x30, 0x32), (0x29, 0x31, 0x32), (0x30, 0x31, 0x80)])
def test_bad_addresses_are_refused(addresses: tuple[int, ...]) -> None:
    with pytest.raises(ProximityError, match="must be distinct 7-bit addresses"):
        place_sensors(EmulatedBus([]), addresses, LOG)


def test_a_missing_bus_names_the_bus_and_what_to_check() -> None:
    with pytest.raises(ProximityError) as e:
        open_bus(smbus2.SMBus, 99)
    text = str(e.value)
    assert "I2C bus 99 (/dev/i2c-99) does not exist" in text
    assert "ls /dev/i2c-*" in text and "--set sensors.i2c_bus=N" in text


def test_a_bus_without_permission_says_which_group() -> None:
    def denied(number: int) -> None:
        raise PermissionError(13, "Permission denied", f"/dev/i2c-{number}")

    with pytest.raises(ProximityError, match="add the user to the i2c group"):
        open_bus(denied, 1)


# -- readings ------------------------------------------------------------------------------


def test_readings_go_through_the_shared_mapping() -> None:
    cfg = Sensors()
    devices = [EmulatedVL53L0X(address=0x30, range_mm=250),
               EmulatedVL53L0X(address=0x31, range_mm=8190),
               EmulatedVL53L0X(address=0x32, range_mm=300, device_status=8)]
    assert ranging_sensors(devices, cfg).read() == ((250.0, None, None), (0, 4, 3))


def test_a_failed_read_gives_none_with_a_status_and_the_sensor_recovers() -> None:
    cfg = Sensors()
    devices = [EmulatedVL53L0X(address=a, range_mm=400) for a in ADDRESSES]
    sensors = ranging_sensors(devices, cfg)
    devices[1].failing = 2
    for _ in range(2):
        assert sensors.read() == ((400.0, None, 400.0), (0, ranging.STATUS_READ_ERROR, 0))
    assert sensors.read() == ((400.0, 400.0, 400.0), (0, 0, 0))
    assert sensors.errors == [0, 2, 0] and sensors.in_a_row == [0, 0, 0]


def test_a_sensor_that_keeps_failing_stops_the_driver_naming_it() -> None:
    cfg = Sensors(max_read_errors=3)
    devices = [EmulatedVL53L0X(address=a) for a in ADDRESSES]
    sensors = ranging_sensors(devices, cfg)
    devices[2].stalled = True
    for _ in range(2):
        assert sensors.read()[1] == (0, 0, ranging.STATUS_READ_ERROR)
    with pytest.raises(ProximityError, match=r"sensor 2 \(VL53L0X at 0x32\) failed 3 reads in "
                       r"a row \(the last: .*a measurement did not come"):
        sensors.read()


# -- the process -----------------------------------------------------------------------------


def finish(proc: subprocess.Popen, timeout_s: float = 30.0) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"the driver did not exit within {timeout_s} s:\n{out}")
    return proc.returncode, out


def test_driver_publishes_the_emulated_ranges(spawn, client) -> None:
    listen = Heard(client, keys.SENSOR_PROXIMITY)
    proc = spawn("drivers.proximity", "--bus-factory", f"{EMULATOR}:bench_three")
    got = wait_for(lambda: len(listen()) >= 20 and listen(), 30, "20 proximity readings")
    assert proc.poll() is None
    now = time.time()
    for msg in got:
        assert msg.range_mm == (250.0, None, None)
        assert msg.status == (0, ranging.STATUS_NO_TARGET, ranging.STATUS_SIGNAL_FAIL)
        assert msg.tick == -1 and now - 30 < msg.t <= now
    budget_s = Sensors().timing_budget_s
    spacing_s = statistics.median(b.t - a.t for a, b in itertools.pairwise(got))
    assert 0.5 * budget_s < spacing_s < 2.0 * budget_s


def test_a_missing_bus_stops_the_process_naming_it(spawn, tmp_path) -> None:
    config = tmp_path / "bus99.toml"
    config.write_text("[sensors]\ni2c_bus = 99\n")
    code, out = finish(spawn("drivers.proximity", "--config", str(config)))
    assert code != 0
    assert "I2C bus 99 (/dev/i2c-99) does not exist" in out and "ls /dev/i2c-*" in out


def test_a_missing_sensor_stops_the_process_naming_it(spawn) -> None:
    code, out = finish(spawn("drivers.proximity", "--bus-factory",
                             f"{EMULATOR}:bench_sensor_1_missing"))
    assert code != 0
    assert "sensor 1 does not answer at 0x31" in out and "i2cdetect -y 1" in out


def test_a_sensor_dying_while_ranging_stops_the_process(spawn, client) -> None:
    listen = Heard(client, keys.SENSOR_PROXIMITY)
    code, out = finish(spawn("drivers.proximity", "--bus-factory",
                             f"{EMULATOR}:bench_sensor_2_dies"))
    assert code != 0
    assert "sensor 2 (VL53L0X at 0x32) failed 10 reads in a row" in out
    got = wait_for(listen, 5, "the readings before the stop")
    assert all(m.range_mm == (400.0, 400.0, None) for m in got)
    assert all(m.status == (0, 0, ranging.STATUS_READ_ERROR) for m in got)


def test_readdress_moves_the_waiting_sensor_without_a_router() -> None:
    proc = python("-m", "drivers.proximity", "--readdress", "--bus-factory",
                  f"{EMULATOR}:bench_three", stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    code, out = finish(proc)
    assert code == 0, out
    assert "moved sensor 2 from 0x29 to 0x32" in out
    assert "sensor 2 at 0x32: answers" in out


def test_help_works() -> None:
    code, out = finish(python("-m", "drivers.proximity", "--help", stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT))
    assert code == 0 and "--bus-factory" in out and "--readdress" in out


def test_readdress_with_nothing_to_move_names_the_missing_sensor() -> None:
    proc = python("-m", "drivers.proximity", "--readdress", "--bus-factory",
                  f"{EMULATOR}:bench_sensor_1_missing", stdout=subprocess.PIPE,
                  stderr=subprocess.STDOUT)
    code, out = finish(proc)
    assert code == 1
    assert "sensor 1 at 0x31: missing" in out and "sensor 1 does not answer at 0x31" in out
