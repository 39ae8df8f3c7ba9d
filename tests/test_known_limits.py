"""Known answers for the limits the host enforces before anything moves (hal/robot.py's
`make_waveforms`, `Spine`, hal/sim_robot.py's clip and over-current guard, hal/firmware/robot.py's
lower-of-user-and-device limits) and for `crawler/wiring.py` (`--set limits.*`, the device ports'
argument checks, the operator prompt).

Every boundary is pinned on both sides: exactly at a limit passes, just above it fails. The peak
slider speed of a duty-factor-D wave is 2π·f·A / (2·min(D, 1−D)) (the fastest half of the period
lasts min(D, 1−D)/f instead of 1/(2f)); it is checked for several D so that a check that forgot
the duty term, or took max instead of min, fails here.
"""

from __future__ import annotations

import io
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

import firmware_protocol as fp
from crawler.wiring import (
    _operator_prompt,
    make_device_port,
    make_servo_emulator,
    open_robot,
    open_servo_robot,
    plant_factory,
    run_servo_emulator,
    servo_limits,
    sim_params,
    stiffness_plant_factory,
)
from firmware_protocol.waveform import ServoWave
from hal.errors import DeviceFault, DeviceUriError, HalError, LimitError, LinkError, ProtocolMismatch
from hal.firmware.device_ports import FaultPlan, PtyPort
from hal.firmware.robot import DeviceRobot, _Run
from hal.firmware.session import TelemetryFrames
from hal.firmware.virtual_firmware import VirtualFirmware
from hal.robot import RobotInfo, ServoLimits, Spine, TelemetryBlock, WaveformCommand, stop_on_signals
from hal.sim_robot import SimRobot

PARAMS = sim_params()


def sim_robot(*limits: ServoLimits) -> SimRobot:
    return SimRobot(plant_factory(PARAMS), limits or None)


# ------------------------------------------------------------------------------ peak slider speed

# (D, peak speed in mm/s of A = 10 mm at f = 1 Hz): 2π·1·10 / (2·min(D, 1−D)) = 20π / (2·min(D, 1−D))
PEAKS = [
    (0.5, 62.83185307179586),  # 20π / 1.0
    (0.25, 125.66370614359172),  # 20π / 0.5 = 40π
    (0.75, 125.66370614359172),  # min(0.75, 0.25) = 0.25: the same as D = 0.25
    (0.1, 314.1592653589793),  # 20π / 0.2 = 100π
    (0.9, 314.1592653589793),  # min(0.9, 0.1) = 0.1
]


@pytest.mark.parametrize(("duty", "peak_mm_s"), PEAKS)
def test_peak_speed_check_passes_at_the_limit_and_fails_just_above_for_each_duty(
    duty: float, peak_mm_s: float
) -> None:
    # The limit is the documented formula itself, evaluated here: the boundary must be exact.
    limit = 2 * math.pi * 1.0 * 10.0 / (2 * min(duty, 1 - duty))
    assert limit == pytest.approx(peak_mm_s, rel=1e-12)  # the hand-computed figure above
    robot = sim_robot(ServoLimits(speed_mm_s=limit), ServoLimits(speed_mm_s=limit))
    cmd = robot.make_waveforms(amplitude_mm=10.0, frequency_hz=1.0, phase_deg=180.0, duty=duty)
    assert cmd.waves[0].duty == duty
    with pytest.raises(LimitError) as err:
        robot.make_waveforms(amplitude_mm=10.0, frequency_hz=1.0 + 1e-9, phase_deg=180.0, duty=duty)
    assert str(err.value) == (
        f"servo 0: peak slider speed {peak_mm_s:.0f} mm/s (2π·f·A / 2min(D, 1−D)) exceeds the "
        f"speed limit of {limit:g} mm/s"
    )


def test_peak_speed_check_uses_the_duty_term_against_the_default_limit() -> None:
    # Default speed limit 400 mm/s. A = 10 mm, f = 3 Hz: a sine (D = 0.5) peaks at 2π·3·10 = 188.5
    # mm/s and passes; at D = 0.2 the fast half is 2.5× shorter: 188.5 / 0.4 = 471.2 mm/s > 400.
    robot = sim_robot()
    robot.make_waveforms(amplitude_mm=10.0, frequency_hz=3.0, phase_deg=0.0, duty=0.5)
    with pytest.raises(LimitError, match=r"peak slider speed 471 mm/s .* speed limit of 400 mm/s"):
        robot.make_waveforms(amplitude_mm=10.0, frequency_hz=3.0, phase_deg=0.0, duty=0.2)
    with pytest.raises(LimitError, match=r"peak slider speed 471 mm/s"):
        robot.make_waveforms(amplitude_mm=10.0, frequency_hz=3.0, phase_deg=0.0, duty=0.8)


def test_each_servo_is_checked_against_its_own_speed_limit() -> None:
    # 2π·1·10 = 62.8 mm/s: inside the rear's 100 mm/s, outside the front's 50 mm/s.
    robot = sim_robot(ServoLimits(speed_mm_s=100.0), ServoLimits(speed_mm_s=50.0))
    with pytest.raises(LimitError, match=r"^servo 1: peak slider speed 63 mm/s .* of 50 mm/s$"):
        robot.make_waveforms(amplitude_mm=10.0, frequency_hz=1.0, phase_deg=0.0)


def test_a_still_wave_has_no_speed() -> None:
    # f = 0: the peak speed is 0, which passes even a 0.001 mm/s limit.
    robot = sim_robot(ServoLimits(speed_mm_s=0.001), ServoLimits(speed_mm_s=0.001))
    cmd = robot.make_waveforms(amplitude_mm=10.0, frequency_hz=0.0, phase_deg=0.0)
    assert cmd.waves[0].frequency_hz == 0.0


@pytest.mark.parametrize("duty", [0.0, 1.0, -0.25, 1.5])
def test_a_duty_outside_0_to_1_is_refused_as_a_duty_not_as_a_speed(duty: float) -> None:
    # Outside 0 < D < 1 the speed formula has no meaning (min(D, 1−D) ≤ 0): the wave's own check
    # names the duty, even when the speed limit is tiny.
    robot = sim_robot(ServoLimits(speed_mm_s=0.5), ServoLimits(speed_mm_s=0.5))
    with pytest.raises(LimitError) as err:
        robot.make_waveforms(amplitude_mm=1.0, frequency_hz=1.0, phase_deg=0.0, duty=duty)
    assert str(err.value) == f"ServoWave.duty = {duty!r} is not allowed"
    assert isinstance(err.value.__cause__, fp.LocalProtocolError)


def test_a_bad_wave_value_is_a_limit_error_naming_it() -> None:
    with pytest.raises(LimitError, match=r"^ServoWave.frequency_hz = -1.0 is not allowed$"):
        sim_robot().make_waveforms(amplitude_mm=1.0, frequency_hz=-1.0, phase_deg=0.0)
    with pytest.raises(LimitError, match=r"^ServoWave.alpha_per_s = 0.0 is not allowed$"):
        sim_robot().make_waveforms(amplitude_mm=1.0, frequency_hz=1.0, phase_deg=0.0, alpha_per_s=0.0)


# ------------------------------------------------------------------------------------- travel


@pytest.mark.parametrize(
    ("amplitude_mm", "offset_mm"),
    [(15.0, 0.0), (10.0, 5.0), (10.0, -5.0), (0.0, -15.0), (7.5, 7.5)],
)
def test_travel_check_passes_when_amplitude_plus_offset_is_exactly_the_travel(
    amplitude_mm: float, offset_mm: float
) -> None:
    # default travel 15 mm: |offset| + A = 15 in every row
    cmd = sim_robot().make_waveforms(
        amplitude_mm=amplitude_mm, frequency_hz=0.5, phase_deg=0.0, offset_mm=offset_mm
    )
    assert cmd.waves[0].offset_m == pytest.approx(offset_mm * 1e-3)


@pytest.mark.parametrize(
    ("amplitude_mm", "offset_mm", "text"),
    [
        (15.5, 0.0, "amplitude 15.5 mm + |offset| 0 mm = 15.5 mm"),
        (10.0, 5.5, "amplitude 10 mm + |offset| 5.5 mm = 15.5 mm"),
        # a negative offset counts by its size: 10 + |−5.5| = 15.5 (not 10 − 5.5 = 4.5)
        (10.0, -5.5, "amplitude 10 mm + |offset| 5.5 mm = 15.5 mm"),
    ],
)
def test_travel_check_fails_just_beyond_the_travel_and_says_the_sum(
    amplitude_mm: float, offset_mm: float, text: str
) -> None:
    with pytest.raises(LimitError) as err:
        sim_robot().make_waveforms(
            amplitude_mm=amplitude_mm, frequency_hz=0.5, phase_deg=0.0, offset_mm=offset_mm
        )
    assert str(err.value) == f"servo 0: {text} exceeds the travel limit of 15 mm"


def test_travel_check_is_exact_at_a_hair_above_the_limit() -> None:
    with pytest.raises(LimitError, match="exceeds the travel limit of 15 mm"):
        sim_robot().make_waveforms(amplitude_mm=15.0 + 1e-9, frequency_hz=0.5, phase_deg=0.0)


def test_each_servo_is_checked_against_its_own_travel() -> None:
    robot = sim_robot(ServoLimits(travel_mm=12.0), ServoLimits(travel_mm=8.0))
    with pytest.raises(
        LimitError, match=r"^servo 1: amplitude 9 mm .* = 9 mm exceeds the travel limit of 8 mm$"
    ):
        robot.make_waveforms(amplitude_mm=9.0, frequency_hz=0.5, phase_deg=0.0)
    robot.make_waveforms(amplitude_mm=8.0, frequency_hz=0.5, phase_deg=0.0)


def test_travel_is_checked_before_speed() -> None:
    # both exceeded (20 mm > 15 mm; 2π·10·20 = 1257 mm/s > 400 mm/s): travel is the one reported
    with pytest.raises(LimitError, match="travel limit"):
        sim_robot().make_waveforms(amplitude_mm=20.0, frequency_hz=10.0, phase_deg=0.0)


# ------------------------------------------------------------------- which limit binds, the waves


def test_the_device_maximum_is_named_when_it_is_the_limit_that_binds() -> None:
    robot = sim_robot(
        ServoLimits(travel_mm=10.0, speed_mm_s=300.0), ServoLimits(travel_mm=10.0, speed_mm_s=300.0)
    )
    # the device allows exactly the user's travel (a tie names the device) but more speed
    robot.device_limits = (ServoLimits(travel_mm=10.0, speed_mm_s=500.0),)
    with pytest.raises(LimitError) as err:
        robot.make_waveforms(amplitude_mm=11.0, frequency_hz=0.5, phase_deg=0.0)
    assert str(err.value).endswith("exceeds the travel limit of 10 mm (the device's maximum)")
    with pytest.raises(LimitError) as err:
        robot.make_waveforms(amplitude_mm=10.0, frequency_hz=5.0, phase_deg=0.0)  # 314 mm/s
    assert str(err.value).endswith("exceeds the speed limit of 300 mm/s")
    # servo 1 has no device limits reported: nothing to name
    robot2 = sim_robot(ServoLimits(travel_mm=20.0), ServoLimits(travel_mm=10.0))
    robot2.device_limits = (ServoLimits(travel_mm=5.0),)
    with pytest.raises(LimitError) as err:
        robot2.make_waveforms(amplitude_mm=11.0, frequency_hz=0.5, phase_deg=0.0)
    assert str(err.value) == (
        "servo 1: amplitude 11 mm + |offset| 0 mm = 11 mm exceeds the travel limit of 10 mm"
    )


def test_waves_carry_every_value_asked_in_si_units() -> None:
    cmd = sim_robot().make_waveforms(
        amplitude_mm=8.0, frequency_hz=2.5, phase_deg=-90.0, duty=0.4, offset_mm=-3.0,
        coupling_per_s=7.0, alpha_per_s=3.0,
    )  # fmt: skip
    rear, front = cmd.waves
    assert rear == ServoWave(
        amplitude_m=0.008, frequency_hz=2.5, phase_deg=0.0, offset_m=-0.003, duty=0.4,
        coupling_per_s=7.0, alpha_per_s=3.0,
    )  # fmt: skip
    assert front.phase_deg == 270.0  # −90 mod 360
    assert (front.amplitude_m, front.offset_m, front.duty) == (0.008, -0.003, 0.4)
    assert cmd.phase_deg == 270.0
    # front minus rear, mod 360: 30 − 300 = −270 → 90
    rear_300 = ServoWave(amplitude_m=0, frequency_hz=1, phase_deg=300.0)
    front_30 = ServoWave(amplitude_m=0, frequency_hz=1, phase_deg=30.0)
    assert WaveformCommand((rear_300, front_30)).phase_deg == 90.0


def test_default_limits_are_the_documented_ones() -> None:
    assert ServoLimits() == ServoLimits(travel_mm=15.0, current_a=5.0, speed_mm_s=400.0)
    robot = sim_robot()
    assert robot.limits == (ServoLimits(), ServoLimits())
    assert (
        robot.info.servo_count == 2
        and robot.info.uri == "sim"
        and robot.info.virtual
        and robot.info.can_reset
    )


# -------------------------------------------------------------------------------------- spine


@pytest.mark.parametrize("k", [0.1, 1000.0, 7.54])
def test_spring_stiffness_range_includes_its_ends(k: float) -> None:
    assert Spine("spring", k).describe() == f"{k:g} N/mm spring"


@pytest.mark.parametrize("k", [0.0999, 1000.001, math.nan, math.inf, None, -5.0])
def test_spring_stiffness_outside_0_1_to_1000_is_refused(k: float | None) -> None:
    with pytest.raises(ValueError) as err:
        Spine("spring", k)
    assert str(err.value) == f"a spring spine needs a stiffness of 0.1 to 1000 N/mm, not {k!r}"


def test_rigid_spine_has_no_stiffness_and_unknown_kinds_are_refused() -> None:
    assert Spine("rigid").describe() == "rigid plate"
    with pytest.raises(ValueError, match=r"^a rigid spine has no stiffness$"):
        Spine("rigid", 5.0)
    with pytest.raises(ValueError, match=r"^spine must be 'rigid' or 'spring', not 'bent'$"):
        Spine("bent")  # type: ignore[arg-type]


# ------------------------------------------------------------------------ robot info, telemetry


def test_robot_info_as_dict_formats_hash_and_capabilities() -> None:
    caps = int(fp.Capability.OSCILLATOR | fp.Capability.ODOMETRY)
    info = RobotInfo("serial:/dev/x", False, False, 2, "1.2.3", 2, 0x0A5F, caps)
    assert info.as_dict() == {
        "uri": "serial:/dev/x",
        "virtual": False,
        "can_reset": False,
        "servo_count": 2,
        "firmware": "1.2.3",
        "protocol_version": 2,
        "schema_hash": "0x0A5F",
        "capabilities": ["OSCILLATOR", "ODOMETRY"],
    }


def test_telemetry_blocks_are_empty_concatenated_and_cut_by_rows() -> None:
    e = TelemetryBlock.empty(3)
    assert len(e) == 0 and e.position_m.shape == (0, 3) and e.body_x_m.shape == (0, 2)
    assert e.body_pose.shape == (0, 2, 2)
    assert len(TelemetryBlock.concat([])) == 0 and TelemetryBlock.concat([]).position_m.shape == (0, 2)

    def block(t0: float, n: int) -> TelemetryBlock:
        t = t0 + np.arange(n, dtype=float)
        two = np.stack([t, -t], axis=1)
        return TelemetryBlock(t, two, two, two, t, two, t, two)

    both = TelemetryBlock.concat([block(0.0, 2), block(10.0, 3)])
    assert both.time_s.tolist() == [0.0, 1.0, 10.0, 11.0, 12.0]
    assert both.position_m[:, 1].tolist() == [0.0, -1.0, -10.0, -11.0, -12.0]
    assert both.body_pose.shape == (5, 2, 2) and np.isnan(both.body_pose).all()
    first = both.head(3)
    assert len(first) == 3 and first.distance_m.tolist() == [0.0, 1.0, 10.0]
    assert first.body_pose.shape == (3, 2, 2)


# ------------------------------------------------------------------------------ the sim robot


def test_sim_robot_runs_from_its_start_and_clips_commands_to_the_travel() -> None:
    robot = sim_robot(ServoLimits(travel_mm=5.0), ServoLimits(travel_mm=5.0))
    with pytest.raises(HalError, match=r"^place the robot first$"):
        robot.advance(0.1)
    robot.place(Spine("rigid"), seed=1)
    robot.advance(0.05)  # time passes before the start: the run's clock starts at the start
    # 20 mm asked directly (past make_waveforms): the sim robot's clip keeps it within ±5 mm
    wave = ServoWave(amplitude_m=0.020, frequency_hz=2.0, alpha_per_s=50.0)
    robot.start(WaveformCommand((wave, wave)))
    blk = robot.advance(1.0)
    dt = PARAMS.dt_s
    assert len(blk) == round(1.0 / dt)
    assert blk.time_s[0] == pytest.approx(dt) and blk.time_s[-1] == pytest.approx(1.0)
    assert np.max(np.abs(blk.command_m)) == pytest.approx(0.005)
    assert abs(blk.distance_m[0]) < 1e-3  # distance since the start, not since the reset
    assert blk.body_pose.shape == (len(blk), 2, 2)
    tail = robot.stop(timeout_s=5.0)
    assert robot.osc.settled and len(tail) > 0
    assert len(tail) * dt <= 5.0 + 0.1 + 1e-9
    robot.close()
    assert robot.plant is None
    assert len(robot.stop()) == 0  # nothing placed: nothing to stop


def test_sim_robot_over_current_estops_and_names_servo_and_current() -> None:
    robot = sim_robot(ServoLimits(current_a=1e-6), ServoLimits(current_a=5.0))
    robot.place(Spine("rigid"), seed=1)
    robot.start(robot.make_waveforms(amplitude_mm=10.0, frequency_hz=2.0, phase_deg=180.0, alpha_per_s=50.0))
    with pytest.raises(DeviceFault, match=r"^servo 0: current \d+\.\d\d A above the limit 1e-06 A$"):
        for _ in range(20):
            robot.advance(0.1)
    # e-stopped: no oscillator drives the sliders any more
    assert not robot.osc.running.any()
    assert robot.plant is not None


def test_a_robot_left_by_an_exception_is_stopped_then_closed() -> None:
    robot = sim_robot()
    with pytest.raises(RuntimeError), robot:
        robot.place(Spine("rigid"), seed=1)
        robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=0.0))
        robot.advance(0.2)
        assert robot.safe_stop() == "soft stop"
        raise RuntimeError
    assert robot.plant is None


def test_stop_on_signals_turns_sigterm_into_an_interrupt_and_restores_handlers() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt, match=r"^signal SIGTERM$"), stop_on_signals():
        os.kill(os.getpid(), signal.SIGTERM)
        threading.Event().wait(2.0)  # the handler raises here, at once
    assert signal.getsignal(signal.SIGTERM) is before
    seen: list[object] = []

    def elsewhere() -> None:
        with stop_on_signals():
            seen.append(signal.getsignal(signal.SIGTERM))

    t = threading.Thread(target=elsewhere)
    t.start()
    t.join()
    assert seen == [before]  # off the main thread it changes nothing


# ------------------------------------------------------------------ device limits, the lower wins


@contextmanager
def device(
    speed: float = 4.0, *, lacks: int = 0, boot_at_s: float = 0.0, **kwargs: Any
) -> Iterator[tuple[str, VirtualFirmware, io.StringIO]]:
    """`firmware()`, with the firmware itself and its event log at hand; `lacks` takes capabilities
    away (a real robot has no VIRTUAL), `boot_at_s` starts its clock there."""
    events = io.StringIO()
    port = PtyPort()
    fw = VirtualFirmware(port, stiffness_plant_factory(PARAMS), speed=speed, events=events, **kwargs)
    fw.capabilities &= ~lacks
    fw.tick = round(boot_at_s / fw.dt)
    fw.start()
    try:
        yield port.describe(), fw, events
    finally:
        fw.stop()
        port.close()


@contextmanager
def placed() -> Iterator[tuple[DeviceRobot, VirtualFirmware, io.StringIO]]:
    """A device robot on `device()`, opened and placed with the rigid plate (seed 1)."""
    with device() as (uri, fw, events), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        robot.place(Spine("rigid"), seed=1)
        yield robot, fw, events


@contextmanager
def firmware(speed: float = 4.0, **kwargs: Any) -> Iterator[str]:
    """The virtual firmware on a pty, on a thread here. 4× device time: faster, and a busy host
    leaves the device's 500 ms watchdog too little wall time."""
    with device(speed, **kwargs) as (uri, _fw, _events):
        yield uri


def test_device_robot_applies_the_lower_of_user_and_device_limits() -> None:
    asked = (ServoLimits(travel_mm=12.0, current_a=2.0, speed_mm_s=500.0),) * 2
    with firmware(maxima=(10.0, 3.0, 300.0)) as uri, open_robot(uri, limits=asked) as robot:
        assert isinstance(robot, DeviceRobot)
        assert robot.device_limits == (ServoLimits(10.0, 3.0, 300.0),) * 2
        assert robot.limits == (ServoLimits(10.0, 2.0, 300.0),) * 2
        with pytest.raises(LimitError) as err:
            robot.make_waveforms(amplitude_mm=10.5, frequency_hz=0.5, phase_deg=0.0)
        assert str(err.value).endswith("travel limit of 10 mm (the device's maximum)")
        # 2π·5·10 = 314 mm/s > 300 mm/s, the device's
        with pytest.raises(
            LimitError, match=r"peak slider speed 314 mm/s .* 300 mm/s \(the device's maximum\)$"
        ):
            robot.make_waveforms(amplitude_mm=10.0, frequency_hz=5.0, phase_deg=0.0)
        robot.make_waveforms(amplitude_mm=10.0, frequency_hz=4.7, phase_deg=0.0)  # 295 mm/s
        assert robot.info.uri == uri and robot.info.virtual and robot.info.can_reset
        assert robot.info.servo_count == 2 and robot.info.firmware == "0.1.0"


def test_device_robot_without_asked_limits_takes_the_device_maxima_below_the_defaults() -> None:
    # defaults 15 mm, 5 A, 400 mm/s; the device's 15 mm, 10 A, 1000 mm/s: the defaults bind
    with firmware() as uri, open_robot(uri) as robot:
        assert robot.limits == (ServoLimits(15.0, 5.0, 400.0),) * 2
        assert robot.device_limits == (ServoLimits(15.0, 10.0, 1000.0),) * 2
        with pytest.raises(LimitError) as err:
            robot.make_waveforms(amplitude_mm=15.5, frequency_hz=0.5, phase_deg=0.0)
        # travel ties (15 = 15): the device's maximum is named
        assert str(err.value).endswith("travel limit of 15 mm (the device's maximum)")
        with pytest.raises(LimitError) as err:
            robot.make_waveforms(amplitude_mm=10.0, frequency_hz=7.0, phase_deg=0.0)  # 440 mm/s
        assert str(err.value).endswith("speed limit of 400 mm/s")


# ------------------------------------------------------------------------ wiring: --set limits.*


def test_servo_limits_none_when_nothing_is_asked() -> None:
    assert servo_limits(None) is None
    assert servo_limits({}) is None


def test_servo_limits_override_only_the_keys_given_for_every_servo() -> None:
    assert servo_limits({"current_a": "3"}) == (ServoLimits(15.0, 3.0, 400.0),) * 2
    assert (
        servo_limits({"travel_mm": "12.5", "speed_mm_s": "250"}, n_servos=3)
        == (ServoLimits(12.5, 5.0, 250.0),) * 3
    )


def test_servo_limits_refuse_an_unknown_key_naming_the_known_ones() -> None:
    with pytest.raises(DeviceUriError) as err:
        servo_limits({"torque": "1"})
    assert (
        str(err.value)
        == "--set limits.torque: unknown limit; expected one of travel_mm, current_a, speed_mm_s"
    )


@pytest.mark.parametrize(
    ("key", "text", "unit"),
    [
        ("travel_mm", "0", "±mm from centre"),
        ("current_a", "-1", "A"),
        ("speed_mm_s", "fast", "mm/s"),
        ("speed_mm_s", "nan", "mm/s"),
        ("travel_mm", "inf", "±mm from centre"),
    ],
)
def test_servo_limits_refuse_a_value_that_is_not_a_positive_number(key: str, text: str, unit: str) -> None:
    with pytest.raises(DeviceUriError) as err:
        servo_limits({key: text})
    assert str(err.value) == f"--set limits.{key}={text}: expected a positive number ({unit})"


def test_the_smallest_positive_limit_is_accepted() -> None:
    assert servo_limits({"current_a": "1e-300"}) == (ServoLimits(15.0, 1e-300, 400.0),) * 2


# ---------------------------------------------------------------- wiring: ports, prompt, robots


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"tcp": "127.0.0.1:http"}, "--tcp '127.0.0.1:http': expected HOST:PORT, e.g. 127.0.0.1:7000"),
        ({"tcp": "127.0.0.1:"}, "--tcp '127.0.0.1:': expected HOST:PORT, e.g. 127.0.0.1:7000"),
        (
            {"can_spec": "serve:127.0.0.1:x"},
            "--can 'serve:127.0.0.1:x': expected serve:HOST:PORT, e.g. serve:127.0.0.1:29536",
        ),
        ({}, "emulate needs one of --serial, --tcp or --can"),
    ],
)
def test_device_port_arguments_are_checked_naming_the_bad_one(kwargs: dict[str, str], message: str) -> None:
    with pytest.raises(DeviceUriError) as err:
        make_device_port(faults=FaultPlan(), **kwargs)
    assert str(err.value) == message


def test_a_can_port_on_an_unknown_interface_names_it() -> None:
    with pytest.raises(DeviceUriError, match=r"^--can nosuchbus:x: "):
        make_device_port(can_spec="nosuchbus:x", faults=FaultPlan())


def test_a_pty_port_is_made_for_serial() -> None:
    port = make_device_port(serial="", faults=FaultPlan())
    try:
        assert isinstance(port, PtyPort) and port.describe().startswith("serial:/dev/pts/")
    finally:
        port.close()


def test_operator_prompt_yes_skips_and_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    _operator_prompt(True)("Fit the spring")
    assert capsys.readouterr().err == "[--yes] Fit the spring\n"


@pytest.mark.parametrize(("answer", "reason"), [("a\n", "operator aborted"), (" Quit \n", "operator aborted"),
                                               ("", "no operator at the prompt")])  # fmt: skip
def test_operator_prompt_abort_and_end_of_input_interrupt(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], answer: str, reason: str
) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO(answer))
    with pytest.raises(KeyboardInterrupt, match=f"^{reason}$"):
        _operator_prompt(False)("Place the robot")
    assert capsys.readouterr().err == "Place the robot "


def test_operator_prompt_enter_goes_on(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("\n"))
    _operator_prompt(False)("Place the robot")  # returns: the operator pressed Enter


def test_open_robot_sim_takes_the_limits_given() -> None:
    lim = (ServoLimits(travel_mm=9.0), ServoLimits(travel_mm=8.0))
    robot = open_robot("sim", limits=lim)
    assert isinstance(robot, SimRobot) and robot.limits == lim
    with pytest.raises(DeviceUriError, match="no servo family 'nosuch'"):
        open_servo_robot("nosuch:x")


# ------------------------------------------------------- the device robot's run bookkeeping


def frames_of(time_s: list[float], flags: list[list[int]]) -> TelemetryFrames:
    n = len(time_s)
    pos = np.array([[0.001 * i, -0.001 * i] for i in range(n)])
    return TelemetryFrames(
        sample_index=np.arange(n, dtype=np.int64),
        time_s=np.array(time_s, dtype=float),
        position_m=pos,
        command_m=pos * 2,
        current_a=pos * 3,
        flags=np.array(flags, dtype=np.int64),
        host_time_s=np.array(time_s, dtype=float),
    )


OSC = int(fp.ServoFlags.OSCILLATING | fp.ServoFlags.ENABLED)


def test_start_is_confirmed_at_the_first_sample_oscillating_on_every_servo() -> None:
    with firmware() as uri, open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        t = [10.000, 10.004, 10.008, 10.012, 10.016]
        # servo 1 starts one sample after servo 0; a lost frame (−1) counts as not oscillating
        flags = [[1, 1], [OSC, -1], [OSC, 1], [OSC, OSC], [OSC, OSC]]
        run = _Run(start_device_s=10.010, cursor_s=10.010)  # asked for within (10.008, 10.012]: kept
        robot._confirm_start(frames_of(t, flags), run)
        assert run.confirmed and run.start_device_s == 10.010
        run = _Run(start_device_s=10.012, cursor_s=10.012)  # exactly the first running sample: kept
        robot._confirm_start(frames_of(t, flags), run)
        assert run.start_device_s == 10.012
        run = _Run(start_device_s=10.002, cursor_s=10.002)  # a late start: the first running sample
        robot._confirm_start(frames_of(t, flags), run)
        assert run.confirmed and run.start_device_s == 10.012
        run = _Run(start_device_s=10.0, cursor_s=10.0)
        robot._confirm_start(frames_of(t[:3], flags[:3]), run)  # not yet running on both
        assert not run.confirmed and run.start_device_s == 10.0
        # running from the very first sample seen: nothing before it bounds the start, so the
        # time asked for stands (it may have committed before these samples)
        run = _Run(start_device_s=9.0, cursor_s=9.0)
        robot._confirm_start(frames_of(t[3:], flags[3:]), run)
        assert run.confirmed and run.start_device_s == 9.0
        run = _Run(start_device_s=10.5, cursor_s=10.5)  # but not one after the first running sample
        robot._confirm_start(frames_of(t[3:], flags[3:]), run)
        assert run.start_device_s == 10.012
        # the window is (the sample before, the first running one]: at the sample before, or earlier,
        # it would have been running there already; so it started late, at the first running sample
        for asked in (10.008, 10.006):
            run = _Run(start_device_s=asked, cursor_s=asked)
            robot._confirm_start(frames_of(t, flags), run)
            assert run.start_device_s == 10.012, asked
        run = _Run(start_device_s=10.005, cursor_s=10.005)  # the second sample seen is the first running
        robot._confirm_start(frames_of(t[2:], flags[2:]), run)
        assert run.start_device_s == 10.012


def test_run_blocks_are_cut_at_the_start_and_take_distance_from_periodic_odometry() -> None:
    with firmware() as uri, open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        t = [10.000, 10.004, 10.008, 10.012, 10.016]
        flags = [[OSC, OSC]] * 5
        run = _Run(start_device_s=10.004, cursor_s=10.004, confirmed=True)
        periodic, finish = int(fp.OdometryEvent.PERIODIC), int(fp.OdometryEvent.FINISH_LINE)
        robot.session.odometry = deque(
            [
                (10.000, 0.5, periodic),
                (10.004, 0.0, periodic),
                (10.014, 0.010, periodic),
                (10.010, 9.0, finish),
            ]
        )
        blk = robot._to_block(frames_of(t, flags), run)
        assert blk.time_s == pytest.approx([0.0, 0.004, 0.008, 0.012])
        assert blk.position_m[:, 0] == pytest.approx([0.001, 0.002, 0.003, 0.004])
        assert blk.command_m[:, 1] == pytest.approx([-0.002, -0.004, -0.006, -0.008])
        assert blk.current_a[:, 0] == pytest.approx([0.003, 0.006, 0.009, 0.012])
        # odometry at 10.004 → 0 m and 10.014 → 10 mm, linear between, held after (the finish-line
        # event and the one before the start are not part of the distance series)
        assert blk.distance_m == pytest.approx([0.0, 0.004, 0.008, 0.010])
        assert np.isnan(blk.foot_slip_m).all() and np.isnan(blk.body_x_m).all()
        assert blk.foot_slip_m.shape == (4, 2) and blk.body_x_m.shape == (4, 2)
        # a finish-line event after the start gives the finish time on the run's clock
        robot._run = run
        assert robot.finish_time_s() == pytest.approx(0.006)
        robot._run = _Run(start_device_s=10.012, cursor_s=10.012, confirmed=True)
        assert robot.finish_time_s() is None  # that event came before this run started
        robot._run = _Run(start_device_s=10.004, cursor_s=10.004)
        assert robot.finish_time_s() is None  # not confirmed yet
        robot.session.odometry = deque()
        blk = robot._to_block(frames_of(t, flags), run)
        assert np.isnan(blk.distance_m).all() and len(blk) == 4  # no odometry: distance unknown
        unconfirmed = _Run(start_device_s=10.0, cursor_s=10.0)
        assert len(robot._to_block(frames_of(t, [[1, 1]] * 5), unconfirmed)) == 0  # not moving yet
        # before the first odometry sample the distance is the first one's, after the last the last's
        robot.session.odometry = deque(
            [(10.006, 0.002, periodic), (10.010, 0.004, periodic), (10.014, 0.010, periodic)]
        )
        blk = robot._to_block(frames_of(t, flags), run)
        assert blk.distance_m == pytest.approx([0.002, 0.003, 0.007, 0.010])
        assert all(getattr(blk, name).dtype == np.float64 for name in TelemetryBlock.__slots__)
        assert np.isnan(blk.spring_deflection_m).all() and blk.spring_deflection_m.shape == (4,)
        assert robot.needs_operator_finish is False  # it measures its distance (ODOMETRY)


def test_device_robot_runs_places_and_recovers_on_the_virtual_firmware() -> None:
    with firmware() as uri, open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        with pytest.raises(HalError, match=r"^start the robot first$"):
            robot.advance(0.1)
        assert len(robot.stop()) == 0  # nothing started: nothing to report
        robot.place(Spine("spring", 7.54), seed=3)
        robot.start(robot.make_waveforms(amplitude_mm=8.0, frequency_hz=2.0, phase_deg=180.0))
        blk = TelemetryBlock.concat([robot.advance(0.25) for _ in range(4)])
        # advance hands over all that has arrived, which on a busy host can run past the 1 s asked
        # (1.066 s seen with a core kept busy): within one more chunk
        assert len(blk) > 100 and blk.time_s[0] >= 0.0 and blk.time_s[-1] <= 1.0 + 0.25
        assert np.all(np.diff(blk.time_s) > 0)
        assert np.nanmax(blk.distance_m) > 0.0  # the virtual robot crawls, by its odometry
        tail = robot.stop()
        assert robot.session.state is fp.DeviceState.IDLE
        assert len(tail) == 0 or tail.time_s[0] > blk.time_s[-1]  # what came after, on the same clock
        assert robot.recover("test") is True  # a virtual device: clear and configure again
        assert robot.session.state is fp.DeviceState.IDLE


def test_a_servo_emulator_prints_its_uri_at_once_serves_a_host_and_returns_130_on_sigterm(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Its stdout a pipe, block-buffered as it is under a parent process: the URI line must be flushed.
    r, w = os.pipe()
    monkeypatch.setattr("sys.stdout", io.TextIOWrapper(os.fdopen(w, "wb", buffering=65536)))
    events = io.StringIO()
    seen: dict[str, object] = {}
    returned = threading.Event()  # the emulator ended by itself: no signal must follow

    def host() -> None:
        # Reads the URI, drives the emulator a little, then stops it as a parent would: SIGTERM.
        try:
            deadline = time.monotonic() + 10.0
            while not returned.is_set() and time.monotonic() < deadline:
                ready, _, _ = __import__("select").select([r], [], [], 0.05)
                if ready:
                    seen["uri"] = os.read(r, 4096).decode().splitlines()[0]
                    with open_robot(str(seen["uri"]), yes=True) as robot:
                        robot.place(Spine("spring", 3.6), seed=4)
                    break
        except Exception as exc:  # reported below, from the main thread
            seen["error"] = exc
        finally:
            if not returned.is_set():
                os.kill(os.getpid(), signal.SIGTERM)

    driver = threading.Thread(target=host)
    driver.start()
    try:
        code = run_servo_emulator("dynamixel", "", PARAMS, speed=2.0, events=events)
    finally:
        returned.set()
        driver.join(15.0)
        os.close(r)
    assert "error" not in seen, seen
    assert code == 130
    assert str(seen.get("uri", "")).startswith("dynamixel:/dev/pts/")
    assert capsys.readouterr().err.endswith("crawler: emulator stopped\n")
    [reset] = [
        e
        for e in map(__import__("json").loads, events.getvalue().splitlines())
        if e["event"] == "reset_plant"
    ]
    assert reset["stiffness_n_per_mm"] == pytest.approx(3.6) and reset["seed"] == 4


def test_open_robot_passes_direct_mode_on_and_refuses_a_mismatched_schema() -> None:
    with firmware() as uri:
        with open_robot(uri) as robot:
            assert isinstance(robot, DeviceRobot) and robot.direct_rate_hz is None  # it has an oscillator
        with open_robot(uri, direct_rate_hz=100.0) as robot:
            assert isinstance(robot, DeviceRobot) and robot.direct_rate_hz == 100.0
    with firmware(schema_hash=0x1234) as uri, pytest.raises(ProtocolMismatch, match="0x1234"):
        open_robot(uri)


@pytest.mark.parametrize(
    ("kwargs", "uri_start", "node"),
    [
        ({"tcp": ":0"}, "serial:socket://127.0.0.1:", None),  # no host: loopback
        ({"tcp": "127.0.0.1:0"}, "serial:socket://127.0.0.1:", None),
        ({"can_spec": "serve:0"}, "can:socketcand:vcan0?host=127.0.0.1&port=", 1),  # default channel
        ({"can_spec": "serve:127.0.0.1:0/vcan7"}, "can:socketcand:vcan7?host=127.0.0.1&port=", 1),
        ({"can_spec": "virtual:h3-ports?node=5"}, "can:virtual:h3-ports", 5),
    ],
)
def test_device_ports_are_made_where_the_arguments_say(
    kwargs: dict[str, str], uri_start: str, node: int | None
) -> None:
    plan = FaultPlan(drop=0.25)
    port = make_device_port(faults=plan, **kwargs)
    try:
        uri = port.describe()
        assert uri.startswith(uri_start), uri
        if "port=" in uri_start or "socket://" in uri_start:
            assert int(uri.rsplit("=" if "port=" in uri_start else ":", 1)[1]) > 0  # a free port was taken
        assert port.faults is plan
        assert getattr(port, "node", None) == node
    finally:
        port.close()


def test_a_pty_port_can_be_named_by_a_link(tmp_path: Path) -> None:
    link = tmp_path / "robot"
    port = make_device_port(serial=str(link), faults=FaultPlan())
    try:
        assert port.describe() == f"serial:{link}" and os.readlink(link).startswith("/dev/pts/")
    finally:
        port.close()


def test_a_servo_family_uri_opens_that_family_s_robot_with_the_limits_asked() -> None:
    emu = make_servo_emulator("dynamixel", "", PARAMS, speed=1.0, events=None)
    stop = threading.Event()
    runner = threading.Thread(target=emu.run, args=(stop,))
    runner.start()
    try:
        uri = emu.describe()
        asked = (ServoLimits(travel_mm=9.0), ServoLimits(travel_mm=9.0))
        with open_robot(uri, limits=asked) as robot:
            assert type(robot).__name__ == "ServoRobot" and robot.info.uri == uri
            assert [lim.travel_mm for lim in robot.limits] == [9.0, 9.0]
    finally:
        stop.set()
        runner.join(5.0)
        emu.close()


def amplitude_of(blk: TelemetryBlock, servo: int = 0) -> float:
    """Half the commanded stroke over the block (m)."""
    c = blk.command_m[:, servo]
    return float((np.nanmax(c) - np.nanmin(c)) / 2)


def test_sim_robot_retargets_through_the_oscillator_and_recovers() -> None:
    robot = sim_robot()
    robot.place(Spine("rigid"), seed=1)
    robot.start(robot.make_waveforms(amplitude_mm=8.0, frequency_hz=2.0, phase_deg=180.0, alpha_per_s=20.0))
    robot.advance(1.0)
    assert amplitude_of(robot.advance(1.0)) == pytest.approx(0.008, rel=0.01)
    # to 4 mm at α = 20/s: after 1 s the amplitude is 4 mm + 4 mm·e^−20, i.e. 4 mm
    robot.retarget(
        robot.make_waveforms(amplitude_mm=4.0, frequency_hz=2.0, phase_deg=180.0, alpha_per_s=20.0)
    )
    robot.advance(1.0)
    assert amplitude_of(robot.advance(1.0)) == pytest.approx(0.004, rel=0.01)
    assert robot.recover("anything") is True  # the sim can always go on
    robot.estop()
    assert not robot.osc.running.any()


def test_device_robot_retargets_estops_and_drives_in_direct_mode() -> None:
    # 3× device speed, not 10×: direct mode streams every setpoint from here, and a busy host at
    # 10× leaves the device's 500 ms watchdog only 50 ms of wall time.
    with firmware(speed=3.0) as uri:
        with open_robot(uri) as robot:
            assert isinstance(robot, DeviceRobot)
            robot.place(Spine("rigid"), seed=1)
            robot.start(
                robot.make_waveforms(amplitude_mm=8.0, frequency_hz=2.0, phase_deg=180.0, alpha_per_s=20.0)
            )
            robot.advance(1.0)
            assert amplitude_of(robot.advance(1.0)) == pytest.approx(0.008, rel=0.03)
            robot.retarget(
                robot.make_waveforms(amplitude_mm=4.0, frequency_hz=2.0, phase_deg=180.0, alpha_per_s=20.0)
            )
            robot.advance(2.0)  # the acked round trips of a retarget take device time
            assert amplitude_of(robot.advance(1.0)) == pytest.approx(0.004, rel=0.03)
            robot.estop()
            deadline = time.monotonic() + 5.0
            while robot.session.state is not fp.DeviceState.ESTOP and time.monotonic() < deadline:
                time.sleep(0.02)  # the next Status says so
            assert robot.session.state is fp.DeviceState.ESTOP
        with open_robot(uri, direct_rate_hz=200.0) as robot:
            assert isinstance(robot, DeviceRobot)
            robot.session.clear_faults()
            robot.place(Spine("rigid"), seed=1)
            robot.start(
                robot.make_waveforms(amplitude_mm=6.0, frequency_hz=2.0, phase_deg=180.0, alpha_per_s=20.0)
            )
            assert robot.streamer is not None
            robot.advance(1.0)
            # streamed from this busy host, a setpoint may miss a crest: at most 2 %, at least 85 %
            assert 0.85 * 0.006 < amplitude_of(robot.advance(1.0)) <= 1.02 * 0.006
            robot.retarget(
                robot.make_waveforms(amplitude_mm=3.0, frequency_hz=2.0, phase_deg=180.0, alpha_per_s=20.0)
            )
            robot.advance(2.0)
            assert 0.85 * 0.003 < amplitude_of(robot.advance(1.0)) <= 1.02 * 0.003
            robot.stop()
            assert robot.session.state is fp.DeviceState.IDLE


def finish_watchers() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "finish-line-enter"]


@pytest.mark.parametrize("stdin_does", ["enter", "end", "nothing"])
def test_without_odometry_the_operator_s_enter_marks_the_finish(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], stdin_does: str
) -> None:
    r, w = os.pipe()
    stdin = os.fdopen(r, "r")
    monkeypatch.setattr("sys.stdin", stdin)
    prompts: list[str] = []
    try:
        with firmware(odometry=False) as uri:
            session_robot = open_robot(uri)
            assert isinstance(session_robot, DeviceRobot)
            robot = DeviceRobot(session_robot.session, uri, operator=prompts.append)
            with robot:
                assert robot.needs_operator_finish
                robot.place(Spine("rigid"), seed=1)
                capsys.readouterr()
                robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=2.0, phase_deg=180.0))
                assert capsys.readouterr().err == "Press Enter when the robot crosses the finish line.\n"
                # a daemon thread waits for the Enter: a host whose operator never comes can still exit
                assert [t.daemon for t in finish_watchers()] == [True]
                robot.advance(0.5)
                assert robot.finish_time_s() is None  # not pressed yet
                if stdin_does != "nothing":
                    os.write(w, b"\n" if stdin_does == "enter" else b"")
                    os.close(w)
                    w = -1
                robot.advance(0.5)
                deadline = time.monotonic() + 5.0
                while stdin_does == "enter" and robot.finish_time_s() is None and time.monotonic() < deadline:
                    time.sleep(0.02)
                finish = robot.finish_time_s()
                run = robot._run
                assert run is not None
                if stdin_does == "enter":
                    # pressed after 0.5 s of the run, and before now (both on the run's clock, as
                    # the host estimates the device's: within a few ms on a quiet host, 0.11 s off
                    # was seen on a loaded CI machine), and long after the start (0)
                    now = robot.session.device_now_s() - run.start_device_s
                    assert finish is not None and 0.3 <= finish <= now + 0.05, (finish, now)
                else:
                    assert finish is None  # end of input, or no input: nobody pressed Enter
                robot.stop()
                assert finish_watchers() == []  # the stop ends the wait, within its 0.1 s poll
                robot.stop()  # and a second stop finds nothing left to end
    finally:
        if w >= 0:
            os.close(w)
        stdin.close()


def test_sim_robot_says_what_it_is_and_counts_time_and_distance_from_each_start() -> None:
    robot = sim_robot()
    caps = int(fp.Capability.VIRTUAL | fp.Capability.PLANT_RESET)
    assert robot.info == RobotInfo(
        "sim", True, True, 2, "in-process sim", fp.PROTOCOL_VERSION, fp.SCHEMA_HASH, caps
    )
    robot.place(Spine("rigid"), seed=1)
    dt = PARAMS.dt_s
    assert robot.advance(0.05).time_s[-1] == pytest.approx(0.05)  # before any start: from the reset
    assert len(robot.advance(dt * 0.4)) == 1  # at least one step, however short the stretch
    cmd = robot.make_waveforms(amplitude_mm=10.0, frequency_hz=2.0, phase_deg=180.0, alpha_per_s=20.0)
    robot.start(cmd)
    first = robot.advance(2.0)
    assert first.distance_m[-1] > 0.02  # it crawled
    robot.start(cmd)  # a new start: the clock and the distance count from here
    again = robot.advance(0.01)
    assert again.time_s[0] == pytest.approx(dt) and abs(again.distance_m[0]) < 1e-3


def test_sim_robot_clips_both_ways_and_names_the_first_servo_over_its_current() -> None:
    robot = sim_robot(ServoLimits(travel_mm=5.0), ServoLimits(travel_mm=5.0))
    robot.place(Spine("rigid"), seed=1)
    wave = ServoWave(amplitude_m=0.020, frequency_hz=2.0, alpha_per_s=50.0)
    robot.start(WaveformCommand((wave, wave)))
    blk = robot.advance(1.0)
    assert np.min(blk.command_m) == pytest.approx(-0.005) and np.max(blk.command_m) == pytest.approx(0.005)
    both = sim_robot(ServoLimits(current_a=1e-9), ServoLimits(current_a=1e-9))
    both.place(Spine("rigid"), seed=1)
    both.start(both.make_waveforms(amplitude_mm=10.0, frequency_hz=2.0, phase_deg=180.0, alpha_per_s=50.0))
    with pytest.raises(DeviceFault, match=r"^servo 0: "):  # the first row over, and in it servo 0
        for _ in range(20):
            both.advance(0.1)


def test_soft_stops_give_up_after_their_timeouts_of_sim_time() -> None:
    # α = 0.2/s takes ~50 s to settle below 1 µm: the stop ends at its timeout instead
    robot = sim_robot()
    robot.place(Spine("rigid"), seed=1)
    robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=0.0, alpha_per_s=0.2))
    robot.advance(0.5)
    tail = robot.stop()
    assert len(tail) * PARAMS.dt_s == pytest.approx(5.0)  # the default 5 s, in 0.1 s blocks
    assert not robot.osc.settled
    assert plant_time(robot, lambda: robot.safe_stop()) == pytest.approx(3.0)  # safe_stop: 3 s


def plant_time(robot: SimRobot, action: object) -> float:
    assert robot.plant is not None and callable(action)
    before = robot.plant.state().time_s
    action()
    return float(robot.plant.state().time_s - before)


def test_leaving_a_robot_by_an_exception_stops_it_softly_first() -> None:
    robot = sim_robot()
    robot.place(Spine("rigid"), seed=1)
    robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=0.0))
    robot.advance(0.2)
    plant = robot.plant
    assert plant is not None
    before = plant.state().time_s
    with pytest.raises(RuntimeError), robot:
        raise RuntimeError
    assert plant.state().time_s > before + 0.5  # the soft stop ran the sliders down
    quiet = sim_robot()
    quiet.place(Spine("rigid"), seed=1)
    plant = quiet.plant
    assert plant is not None
    with quiet:
        pass
    assert plant.state().time_s == 0.0  # a normal exit does not stop (nothing moved): it closes
    assert quiet.plant is None


def test_sim_params_take_the_file_then_the_overrides(tmp_path: Path) -> None:
    config = tmp_path / "c.toml"
    config.write_text("[sim]\nmu_forward = 0.07\nmu_backward = 1.2\n")
    p = sim_params(config, {"mu_forward": "0.06"})
    assert (p.mu_forward, p.mu_backward) == (0.06, 1.2)  # the override wins over the file
    assert sim_params(config).mu_forward == 0.07
    assert sim_params().mu_forward == PARAMS.mu_forward


# ------------------------------------------------- the device robot's start, by what it sends


def logged(events: io.StringIO, kind: str) -> list[dict[str, object]]:
    import json

    return [e for e in map(json.loads, events.getvalue().splitlines()) if e["event"] == kind]


class Spy:
    """Wraps a session's `device_now_s` (optionally `late_s` behind, for the first `stale` reads) and
    `command`, recording what each returned and sent."""

    def __init__(
        self, robot: DeviceRobot, monkeypatch: pytest.MonkeyPatch, *, late_s: float = 0.0, stale: int = 0
    ) -> None:
        s = robot.session
        self.reads: list[tuple[bool, float]] = []
        self.drifts: list[float] = []
        self.sent: list[tuple[type[fp.Message], dict[str, object]]] = []
        real_now, real_command = s.device_now_s, s.command

        def device_now_s(*, fresh: bool = False) -> float:
            self.drifts.append(s.clock.drift)  # as it was before this read's time-sync exchange
            t = real_now(fresh=fresh) - (late_s if len(self.reads) < stale else 0.0)
            self.reads.append((fresh, t))
            return t

        def command(kind: type[fp.Message], **fields: object) -> fp.Ack:
            self.sent.append((kind, fields))
            return real_command(kind, **fields)

        monkeypatch.setattr(s, "device_now_s", device_now_s)
        monkeypatch.setattr(s, "command", command)

    def starts(self) -> list[int]:
        return [int(f["start_time_us"]) for k, f in self.sent if k is fp.Start]  # type: ignore[call-overload]


# A link whose best round trip is 0.1 ms (the 20 ms floor binds) or 5 ms (20 round trips bind); at 4×
# device speed the clock's drift is 4, so the lead in device time is 4 × max(20 ms, 20 × rtt).
@pytest.mark.parametrize(("rtt_s", "lead_s"), [(1e-4, 0.08), (5e-3, 0.4)])
def test_a_start_is_committed_one_lead_time_ahead_of_a_fresh_device_clock(
    monkeypatch: pytest.MonkeyPatch, rtt_s: float, lead_s: float
) -> None:
    from hal.firmware.session import ClockEstimate

    with placed() as (robot, _fw, events):
        monkeypatch.setattr(ClockEstimate, "best_rtt_s", property(lambda self: rtt_s))
        spy = Spy(robot, monkeypatch)
        robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0))
        run = robot._run
        assert run is not None and not run.confirmed
        [(fresh, now)] = spy.reads  # one read of the clock, made fresh by a time-sync exchange
        assert fresh is True
        [drift] = spy.drifts  # the clock's drift when the lead was worked out
        # the host's estimate from a few fresh exchanges: 3.76 and 4.20 on loaded CI hosts; the lead
        # below is judged against the estimate itself, exactly
        assert drift == pytest.approx(4.0, rel=0.15)
        assert run.start_device_s - now == pytest.approx(lead_s * drift / 4.0, abs=1e-9)
        assert spy.starts() == [int(run.start_device_s * 1e6) % (1 << 32)]
        robot.advance(0.2)
        assert logged(events, "start")  # the device took it


def test_a_start_refused_as_past_its_time_is_asked_again_four_times_further_ahead(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from hal.firmware.session import ClockEstimate

    with placed() as (robot, _fw, _):
        monkeypatch.setattr(ClockEstimate, "best_rtt_s", property(lambda self: 1e-4))  # lead: 20 ms
        spy = Spy(robot, monkeypatch, late_s=2.0, stale=1)  # the first read 2 s behind: TIME_PAST
        robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0))
        assert [fresh for fresh, _ in spy.reads] == [True, True]
        run = robot._run
        assert run is not None
        lead = 0.02 * spy.drifts[0]  # worked out once, before the first read, then multiplied
        assert run.start_device_s - spy.reads[1][1] == pytest.approx(4 * lead, abs=1e-9)
        assert len(spy.starts()) == 2
        assert len(robot.advance(0.3)) > 0  # and it runs


def test_a_start_past_its_time_three_times_is_refused_and_nothing_runs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from hal.errors import CommandRefused

    with placed() as (robot, _fw, events):
        spy = Spy(robot, monkeypatch, late_s=30.0, stale=99)
        with pytest.raises(CommandRefused, match=r"Start: TIME_PAST"):
            robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0))
        assert len(spy.reads) == 3 and len(spy.starts()) == 3
        assert robot._run is None
        assert robot.session.state is fp.DeviceState.IDLE and not logged(events, "start")


def test_a_run_that_starts_after_the_device_clock_wraps_is_timed_across_the_wrap() -> None:
    # The device's 32-bit µs clock wraps at 4294.967296 s; boot it 2 s before (0.5 s of wall time).
    wrap_s = (1 << 32) * 1e-6
    with device(boot_at_s=wrap_s - 2.0) as (uri, fw, _), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        assert robot.session.device_now_s() > wrap_s - 2.0  # the host's clock counts on from boot
        robot.place(Spine("rigid"), seed=1)
        deadline = time.monotonic() + 5.0
        while robot.session.device_now_s() < wrap_s + 0.1 and time.monotonic() < deadline:
            time.sleep(0.01)
        robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0))
        run = robot._run
        assert run is not None and run.start_device_s > wrap_s
        blk = TelemetryBlock.concat([robot.advance(0.25) for _ in range(3)])
        # run times from 0, not 4294 s: a wrap mishandled is thousands of seconds off; a host late on
        # a loaded machine takes what has arrived by then (0.802 s seen for 0.75 s asked)
        assert len(blk) > 100 and 0.0 <= blk.time_s[0] < 0.01 and blk.time_s[-1] <= 1.0
        assert fw.first_start_s is not None and fw.first_start_s > wrap_s


M = TypeVar("M", bound=fp.Message)


def sent_messages(
    robot: DeviceRobot, monkeypatch: pytest.MonkeyPatch, kind: type[M], *, lose_first: bool = False
) -> list[tuple[float, M]]:
    """Each unacked message of `kind` the robot sends from now on, with when it went (host clock); a
    streamer made later sends through it too. With `lose_first`, the first one is lost on the way."""
    sent: list[tuple[float, M]] = []
    real = robot.session.send

    def send(msg: fp.Message) -> None:
        if isinstance(msg, kind):
            sent.append((time.monotonic(), msg))
            if lose_first and len(sent) == 1:
                return
        real(msg)

    monkeypatch.setattr(robot.session, "send", send)
    return sent


def test_a_direct_run_streams_from_where_the_sliders_rest_at_the_rate_asked(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    with placed() as (robot, fw, _):
        # a run with a 6 mm offset, stopped: the sliders rest at 6 mm
        robot.start(robot.make_waveforms(amplitude_mm=2.0, frequency_hz=1.0, phase_deg=90.0, offset_mm=6.0))
        robot.advance(1.5)
        robot.stop()
        assert fw.hold == pytest.approx([0.006, 0.006], abs=2e-4)
        direct = DeviceRobot(robot.session, robot.info.uri, direct_rate_hz=100.0)
        sent = sent_messages(direct, monkeypatch, fp.Setpoint)
        direct.start(direct.make_waveforms(amplitude_mm=2.0, frequency_hz=1.0, phase_deg=90.0))
        assert direct.streamer is not None and direct.streamer.rate_hz == 100.0
        assert direct.streamer.drift == robot.session.clock.drift
        direct.advance(0.5)
        first = [m for _, m in sent][:2]
        # one 10 ms period (40 ms of device time) on from 6 mm at α = 5/s: still above 4 mm, not from 0
        assert [m.servo for m in first] == [0, 1] and all(m.position_mm > 4.0 for m in first), first
        assert direct.finish_time_s() is None  # neither a finish-line event nor an operator's Enter


def test_a_direct_soft_stop_that_has_not_settled_by_its_timeout_halts_the_stream() -> None:
    # α = 0.5/s needs ~15 s of device time (4 s here) to bring 4 mm below 1 µm: the stop ends at 0.3 s
    with device() as (uri, _fw, _), open_robot(uri, direct_rate_hz=100.0) as robot:
        assert isinstance(robot, DeviceRobot)
        robot.place(Spine("rigid"), seed=1)
        robot.start(robot.make_waveforms(amplitude_mm=4.0, frequency_hz=1.0, phase_deg=90.0, alpha_per_s=0.5))
        robot.advance(0.5)
        t0 = time.monotonic()
        robot.stop(timeout_s=0.3)
        took = time.monotonic() - t0
        assert robot.streamer is not None and not robot.streamer.settled
        assert took < 2.0, took  # the streamer's 0.3 s and the device's Stop, not the 4 s to settle
        assert robot.session.state is fp.DeviceState.IDLE


@pytest.mark.parametrize(
    ("spine", "seed", "device_seed", "stiffness"),
    [
        (Spine("rigid"), None, 0, None),  # rigid goes as stiffness 0, "no spring"
        (Spine("spring", 7.54), 7, 7, 7.54),
        (Spine("spring", 0.51), (1 << 32) + 5, 5, 0.51),  # the seed is a u32: taken mod 2³²
    ],
)
def test_placing_a_resettable_device_resets_its_plant_with_the_spine_and_seed(
    spine: Spine, seed: int | None, device_seed: int, stiffness: float | None
) -> None:
    with device() as (uri, _fw, events), open_robot(uri) as robot:
        robot.place(spine, seed=seed)
        [reset] = logged(events, "reset_plant")
        assert reset["seed"] == device_seed
        assert reset["stiffness_n_per_mm"] == (
            None if stiffness is None else pytest.approx(stiffness, abs=0.01)
        )


def test_placing_anew_forgets_the_run() -> None:
    with device() as (uri, _fw, _), open_robot(uri) as robot:
        robot.place(Spine("rigid"), seed=1)
        robot.start(robot.make_waveforms(amplitude_mm=2.0, frequency_hz=1.0, phase_deg=90.0))
        robot.advance(0.2)
        robot.stop()
        robot.place(Spine("rigid"), seed=2)
        with pytest.raises(HalError, match=r"^start the robot first$"):
            robot.advance(0.1)
        assert robot.finish_time_s() is None


def test_staging_sends_each_servo_s_wave_in_the_protocol_s_units() -> None:
    # 7.25 and −7.5 mm: a unit slip of 0.1 % (7.257, −7.508) shows in the fields' 0.01 mm steps
    with placed() as (robot, fw, _):
        cmd = robot.make_waveforms(
            amplitude_mm=7.25,
            frequency_hz=1.5,
            phase_deg=-90.0,
            offset_mm=-7.5,
            duty=0.4,
            coupling_per_s=8.0,
            alpha_per_s=6.0,
        )
        robot.start(cmd)
        got = [(st.wave, st.shape) for st in fw.staged]
        for servo, (wave, shape) in enumerate(got):
            assert wave is not None and shape is not None
            assert wave.servo == shape.servo == servo
            assert wave.amplitude_mm == pytest.approx(7.25, abs=1e-3)
            assert wave.frequency_hz == pytest.approx(1.5, abs=1e-3)
            assert shape.offset_mm == pytest.approx(-7.5, abs=1e-3)
            assert shape.duty == pytest.approx(0.4, abs=1e-3)
            assert shape.coupling_per_s == pytest.approx(8.0, abs=1e-2)
            assert shape.alpha_per_s == pytest.approx(6.0, abs=1e-2)
        rear, front = got[0][0], got[1][0]
        assert rear is not None and front is not None
        assert [rear.phase_deg, front.phase_deg] == [0.0, pytest.approx(270.0, abs=0.01)]
        # a wave given beyond a turn goes as its phase within [0, 360)
        turned = WaveformCommand(
            (cmd.waves[0], ServoWave(**{**_wave_fields(cmd.waves[1]), "phase_deg": 725.0}))
        )
        robot.retarget(turned)
        assert fw.staged[1].wave is not None and fw.staged[1].wave.phase_deg == pytest.approx(5.0, abs=0.01)
        robot.stop()


def _wave_fields(w: ServoWave) -> dict[str, float]:
    import dataclasses

    return {f.name: getattr(w, f.name) for f in dataclasses.fields(w)}


@contextmanager
def real_robot_device() -> Iterator[tuple[str, VirtualFirmware]]:
    """The virtual firmware claiming to be a real robot: not VIRTUAL, no PLANT_RESET."""
    with device(lacks=fp.Capability.VIRTUAL | fp.Capability.PLANT_RESET) as (uri, fw, _events):
        yield uri, fw


def test_a_real_robot_is_placed_and_recovered_by_the_operator_and_not_without_one(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with real_robot_device() as (uri, fw), open_robot(uri) as opened:
        assert isinstance(opened, DeviceRobot)
        assert not opened.info.virtual and not opened.info.can_reset
        prompts: list[str] = []
        robot = DeviceRobot(opened.session, uri, operator=prompts.append)
        robot.place(Spine("spring", 3.6), seed=1)
        assert prompts == ["Fit the 3.6 N/mm spring, put the robot at the start line, then press Enter"]
        # it measures its distance (ODOMETRY): the operator is not asked to mark the finish
        robot.start(robot.make_waveforms(amplitude_mm=3.0, frequency_hz=1.0, phase_deg=90.0))
        assert finish_watchers() == [] and len(prompts) == 1
        assert "Press Enter" not in capsys.readouterr().err
        robot.stop()
        assert robot.recover("servo 0 over current") is True
        assert prompts[1] == (
            "The trial faulted (servo 0 over current). Check the robot, then press Enter to clear the fault"
        )
        alone = DeviceRobot(opened.session, uri)  # nobody at the robot
        with pytest.raises(
            HalError, match=r"^this robot must be placed by an operator, and no operator prompt was given$"
        ):
            alone.place(Spine("rigid"), seed=1)
        assert alone.recover("anything") is False  # a real robot's fault is not cleared unseen
        assert fw.state == 1  # IDLE: nothing was reset behind the operator's back


def test_a_device_gone_silent_is_not_recovered_noticed_or_not() -> None:
    with device() as (uri, fw, _), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        fw.stop()
        assert robot.recover("before the host noticed") is False  # its ClearFault goes unanswered
        # The 1 s without Status ran out during the ClearFault's 1.5 s of retries: the link is lost,
        # and clearing the device's faults does not clear that.
        assert isinstance(robot.session.failure, LinkError)
        assert robot.recover("after") is False


# ---------------------------------------------------------------- the sim robot's block, by field


def test_an_empty_block_has_every_field_with_no_rows() -> None:
    e = TelemetryBlock.empty(3)
    shapes = {name: getattr(e, name).shape for name in TelemetryBlock.__slots__}
    assert shapes == {
        "time_s": (0,),
        "position_m": (0, 3),
        "command_m": (0, 3),
        "current_a": (0, 3),
        "distance_m": (0,),
        "foot_slip_m": (0, 3),
        "spring_deflection_m": (0,),
        "body_x_m": (0, 2),
        "body_pose": (0, 2, 2),
    }
    assert all(getattr(e, name).dtype == np.float64 for name in TelemetryBlock.__slots__)


def test_the_sim_robot_reports_the_2d_plant_s_body_poses_and_nan_for_the_line_model() -> None:
    line = sim_robot()
    line.place(Spine("rigid"), seed=3)
    assert line.plant is not None and getattr(line.plant, "seed", None) == 3  # the repetition's scatter
    line.start(line.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0))
    pose = line.advance(0.1).body_pose
    assert (
        pose.shape == (round(0.1 / PARAMS.dt_s), 2, 2) and pose.dtype == np.float64 and np.isnan(pose).all()
    )
    flat = SimRobot(plant_factory(sim_params(overrides={"model": "2d"})))
    flat.place(Spine("rigid"), seed=None)
    flat.start(flat.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0))
    blk = flat.advance(0.1)
    assert blk.body_pose.shape == (len(blk), 2, 2) and np.isfinite(blk.body_pose).all()


def test_the_sim_robot_s_current_guard_trips_above_the_limit_not_at_it() -> None:
    from tests.test_known_trial import ScriptedPlant  # rear servo: 0.3 A and 0.7 A on alternate steps

    at = SimRobot(lambda spine: ScriptedPlant(spine), (ServoLimits(current_a=0.7), ServoLimits()))
    at.place(Spine("rigid"), seed=1)
    at.start(at.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0))
    assert len(at.advance(0.5)) > 0  # 0.7 A is within a 0.7 A limit
    above = SimRobot(lambda spine: ScriptedPlant(spine), (ServoLimits(current_a=0.6999), ServoLimits()))
    above.place(Spine("rigid"), seed=1)
    above.start(above.make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0))
    with pytest.raises(DeviceFault, match=r"^servo 0: current 0\.70 A above the limit 0\.6999 A$"):
        above.advance(0.5)


# --------------------------------------------------------------------- wiring: servos and ports


def test_a_servo_emulator_s_plants_take_the_params_given() -> None:
    custom = sim_params(overrides={"mu_forward": "0.061"})
    emu = make_servo_emulator("dynamixel", "", custom, speed=1.0, events=None)
    try:
        assert getattr(emu.make_plant(3.6), "params", None) == custom
    finally:
        emu.close()


def test_a_servo_robot_s_operator_prompt_follows_yes(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    events = io.StringIO()
    emu = make_servo_emulator("dynamixel", "", PARAMS, speed=1.0, events=events)
    stop = threading.Event()
    runner = threading.Thread(target=emu.run, args=(stop,))
    runner.start()
    try:
        with open_servo_robot(emu.describe(), yes=True) as robot:
            robot._operator("Fit the rigid plate")  # type: ignore[attr-defined]
            assert capsys.readouterr().err == "[--yes] Fit the rigid plate\n"
            robot.place(Spine("spring", 7.54), seed=2)  # the emulator's plant, from these params
        resets = [
            e
            for e in map(__import__("json").loads, events.getvalue().splitlines())
            if e["event"] == "reset_plant"
        ]
        assert [e["stiffness_n_per_mm"] for e in resets] == [pytest.approx(7.54)]
        monkeypatch.setattr("sys.stdin", io.StringIO("abort\n"))
        # without --yes the operator answers
        with open_servo_robot(emu.describe()) as robot, pytest.raises(KeyboardInterrupt, match="aborted"):
            robot._operator("Fit the rigid plate")  # type: ignore[attr-defined]
    finally:
        stop.set()
        runner.join(5.0)
        emu.close()


def test_a_serial_port_carries_its_fault_plan() -> None:
    plan = FaultPlan(drop=0.5, seed=3)
    port = make_device_port(serial="", faults=plan)
    try:
        assert port.describe().startswith("serial:/dev/pts/") and port.faults is plan
    finally:
        port.close()


def test_a_can_port_opens_its_bus_on_the_channel_and_with_the_options_named() -> None:
    port = make_device_port(can_spec="virtual:h3-own?node=5&receive_own_messages=1", faults=FaultPlan())
    try:
        bus = port.bus  # type: ignore[attr-defined]
        assert bus.channel_info == "Virtual bus channel h3-own"
        bus.send(__import__("can").Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        echo = bus.recv(1.0)  # receive_own_messages reached the bus
        assert echo is not None and echo.arbitration_id == 0x123
    finally:
        port.close()


# ------------------------------------------------------------ wiring: what open_robot passes on


def test_open_robot_builds_the_sim_from_the_params_given_or_the_defaults() -> None:
    custom = sim_params(overrides={"mu_forward": "0.061"})
    robot = open_robot("sim", params=custom)
    assert isinstance(robot, SimRobot)
    robot.place(Spine("spring", 7.54), seed=None)
    plant = robot.plant
    assert plant is not None and getattr(plant, "params", None) == custom
    assert (getattr(plant, "spine", None), getattr(plant, "stiffness_n_per_mm", None)) == ("spring", 7.54)
    default = open_robot("sim")
    assert isinstance(default, SimRobot)
    default.place(Spine("rigid"), seed=None)
    assert (
        default.plant is not None and getattr(default.plant, "params", None) == __import__("sim").SimParams()
    )


def test_the_virtual_firmware_s_plants_take_the_params_and_the_stiffness() -> None:
    custom = sim_params(overrides={"mu_forward": "0.061"})
    make = stiffness_plant_factory(custom)
    spring, rigid = make(3.6), make(None)
    assert [getattr(p, "params", None) == custom for p in (spring, rigid)] == [True, True]
    assert (getattr(spring, "spine", None), getattr(spring, "stiffness_n_per_mm", None)) == ("spring", 3.6)
    assert getattr(rigid, "spine", None) == "rigid"


def test_open_robot_gives_a_real_robot_the_operator_prompt_and_yes_answers_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    with real_robot_device() as (uri, _fw):
        with open_robot(uri, yes=True) as robot:
            robot.place(Spine("rigid"), seed=1)
            assert capsys.readouterr().err.startswith("[--yes] Fit the rigid plate, put the robot")
        monkeypatch.setattr("sys.stdin", io.StringIO("quit\n"))
        with open_robot(uri) as robot, pytest.raises(KeyboardInterrupt, match="operator aborted"):
            robot.place(Spine("rigid"), seed=1)  # without --yes the operator answers, here "quit"


def test_open_robot_passes_yes_to_a_servo_family(capsys: pytest.CaptureFixture[str]) -> None:
    emu = make_servo_emulator("dynamixel", "", PARAMS, speed=1.0, events=None)
    stop = threading.Event()
    runner = threading.Thread(target=emu.run, args=(stop,))
    runner.start()
    try:
        with open_robot(emu.describe(), yes=True) as robot:
            robot._operator("Check the robot")  # type: ignore[attr-defined]
            assert capsys.readouterr().err == "[--yes] Check the robot\n"
    finally:
        stop.set()
        runner.join(5.0)
        emu.close()


def test_open_robot_logs_can_traffic_where_the_uri_or_the_caller_says(tmp_path: Path) -> None:
    from hal.firmware.session import SessionConfig

    port = make_device_port(can_spec="virtual:h3-log?node=3", faults=FaultPlan())
    fw = VirtualFirmware(port, stiffness_plant_factory(PARAMS), speed=4.0)
    fw.start()
    try:
        by_uri, by_caller = tmp_path / "uri.asc", tmp_path / "caller.asc"
        config = SessionConfig(telemetry_rate_hz=250)
        with open_robot(f"can:virtual:h3-log?node=3&log={by_uri}", session_config=config) as robot:
            assert (
                isinstance(robot, DeviceRobot) and robot.session.config is config
            )  # (its handshake is logged)
        assert by_uri.stat().st_size > 0
        other = tmp_path / "other.asc"
        with open_robot(f"can:virtual:h3-log?node=3&log={other}", can_log=by_caller):
            pass
        assert by_caller.stat().st_size > 0 and not other.exists()  # the caller's wins
        with open_robot("can:virtual:h3-log?node=3") as robot:  # no log asked: none written
            assert isinstance(robot, DeviceRobot) and robot.session.config == SessionConfig()
    finally:
        fw.stop()
        port.close()


# --------------------------------------------------- the device robot: what it is and how it waits


def test_a_device_robot_says_what_the_device_reported() -> None:
    from hal.firmware.links import open_link
    from hal.firmware.session import DeviceSession
    from hal.uri import parse_device_uri

    with device() as (uri, _fw, _), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        assert (robot.info.protocol_version, robot.info.schema_hash) == (fp.PROTOCOL_VERSION, fp.SCHEMA_HASH)
        # a firmware that reports no maxima: the limits asked (or the defaults) apply as they are
        robot.session.device_limits.clear()
        asked = (ServoLimits(travel_mm=12.0), ServoLimits(travel_mm=11.0))
        unreported = DeviceRobot(robot.session, uri, asked)
        assert unreported.limits == asked and unreported.device_limits is None
        unopened = DeviceSession(open_link(parse_device_uri(uri)))
        try:
            with pytest.raises(HalError, match=r"^open the session first$"):
                DeviceRobot(unopened, uri)
        finally:
            unopened.close()


def test_a_device_without_an_oscillator_is_driven_in_direct_mode_at_250_hz() -> None:
    with device(lacks=fp.Capability.OSCILLATOR) as (uri, _fw, _), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot) and robot.direct_rate_hz == 250.0


def test_telemetry_that_stops_while_status_goes_on_ends_the_run_naming_the_gap() -> None:
    from hal.errors import TelemetryTimeout

    with device() as (uri, fw, _), open_robot(uri) as robot:
        assert isinstance(robot, DeviceRobot)
        s = robot.session
        robot.place(Spine("rigid"), seed=1)
        robot.start(robot.make_waveforms(amplitude_mm=3.0, frequency_hz=1.0, phase_deg=90.0))
        # 0.15 s into a 1.2 s stretch (0.6 s of device time) the firmware's telemetry stops (a fault
        # of the firmware: nothing the host asked for), its Status goes on
        off = threading.Timer(0.15, lambda: setattr(fw.cfg, "telemetry_hz", 0))
        drift = s.clock.drift
        wall = 1.2 / drift + s.config.link_timeout_s + 1.0  # its device time, and the link's margins
        t0 = time.monotonic()
        off.start()
        with pytest.raises(TelemetryTimeout) as err:
            robot.advance(1.2)
        took = time.monotonic() - t0
        off.join()
        assert took == pytest.approx(wall, abs=0.5)
        text = str(err.value)
        assert text.endswith(f"while the robot ran (the host waited {wall:.1f} s)"), text
        # the gap counts from the last sample that came, not from the start of the stretch
        gap = float(text.split("no telemetry for ")[1].split(" s")[0])
        newest = s.newest_sample_s()
        run = robot._run
        assert newest is not None and run is not None and newest - run.cursor_s > 0.3
        assert gap == pytest.approx(s.device_now_s() - newest, abs=0.1 + 0.02 * drift)


def test_a_direct_run_never_streams_a_setpoint_beyond_the_travel(monkeypatch: pytest.MonkeyPatch) -> None:
    with device() as (uri, _fw, _), open_robot(uri, direct_rate_hz=100.0) as robot:
        assert isinstance(robot, DeviceRobot)
        robot.place(Spine("rigid"), seed=1)
        sent = sent_messages(robot, monkeypatch, fp.Setpoint)
        wave = ServoWave(amplitude_m=0.020, frequency_hz=1.0, alpha_per_s=50.0)  # 20 mm, past make_waveforms
        robot.start(WaveformCommand((wave, wave)))
        robot.advance(1.0)
        robot.stop()
        mm = [abs(m.position_mm) for _, m in sent]
        assert len(mm) > 20 and max(mm) == pytest.approx(15.0)  # clipped at the 15 mm travel


def test_make_waveforms_defaults_are_the_paper_s_coupling_and_decay() -> None:
    cmd = sim_robot().make_waveforms(amplitude_mm=5.0, frequency_hz=1.0, phase_deg=90.0)
    assert [(w.coupling_per_s, w.alpha_per_s, w.duty, w.offset_m) for w in cmd.waves] == [
        (10.0, 5.0, 0.5, 0.0)
    ] * 2
    assert cmd.waves[0].phase_deg == 0.0 and cmd.waves[1].phase_deg == 90.0


# --------------------------------------------------------------- the device robot's soft stop


def test_a_soft_stop_sends_one_stop_and_returns_once_the_device_rests(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    with placed() as (robot, _fw, _):
        # α = 20/s: 4 mm decays below 1 µm in 0.4 s of device time, 0.1 s here
        robot.start(
            robot.make_waveforms(amplitude_mm=4.0, frequency_hz=1.0, phase_deg=90.0, alpha_per_s=20.0)
        )
        robot.advance(0.4)
        sent = sent_messages(robot, monkeypatch, fp.Stop)
        t0 = time.monotonic()
        robot.stop()
        took = time.monotonic() - t0
        assert robot.session.state is fp.DeviceState.IDLE and len(sent) == 1
        assert took < 0.9, took  # the decay and two Status, not the 5 s timeout
        # α = 5/s takes 0.43 s here, past the 0.25 s after which a Stop still RUNNING is resent: a
        # device that says STOPPING got it, and is not sent another
        robot.start(robot.make_waveforms(amplitude_mm=4.0, frequency_hz=1.0, phase_deg=90.0, alpha_per_s=5.0))
        robot.advance(0.4)
        robot.stop()
        assert robot.session.state is fp.DeviceState.IDLE and len(sent) == 2


def test_a_stop_lost_on_the_way_is_sent_again_a_quarter_second_later(monkeypatch: pytest.MonkeyPatch) -> None:
    with placed() as (robot, _fw, events):
        robot.start(
            robot.make_waveforms(amplitude_mm=4.0, frequency_hz=1.0, phase_deg=90.0, alpha_per_s=20.0)
        )
        robot.advance(0.4)
        sent = sent_messages(robot, monkeypatch, fp.Stop, lose_first=True)
        robot.stop()
        assert robot.session.state is fp.DeviceState.IDLE
        assert len(sent) == 2, sent  # the lost one and its resend; STOPPING then, so no third
        assert 0.2 < sent[1][0] - sent[0][0] < 0.6
        assert len(logged(events, "stop")) == 1  # the device saw one Stop


def test_a_direct_soft_stop_streams_the_decay_to_rest_before_the_device_stops() -> None:
    with device() as (uri, _fw, _), open_robot(uri, direct_rate_hz=100.0) as robot:
        assert isinstance(robot, DeviceRobot)
        robot.place(Spine("rigid"), seed=1)
        robot.start(
            robot.make_waveforms(amplitude_mm=4.0, frequency_hz=1.0, phase_deg=90.0, alpha_per_s=20.0)
        )
        robot.advance(0.4)
        t0 = time.monotonic()
        robot.stop()
        took = time.monotonic() - t0
        assert robot.streamer is not None and robot.streamer.settled  # streamed down to rest, not cut
        assert took < 0.9, took
        assert robot.session.state is fp.DeviceState.IDLE
