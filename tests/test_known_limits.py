"""Known answers for the limits the host enforces before anything moves (hal/robot.py's
`make_waveforms`, `Spine`, the sim robot's clip and over-current guard, the device robot's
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
from hal.backends.device_ports import FaultPlan, PtyPort
from hal.backends.session import TelemetryFrames
from hal.backends.virtual_firmware import VirtualFirmware
from hal.errors import DeviceFault, DeviceUriError, HalError, LimitError, ProtocolMismatch
from hal.robot import (
    DeviceRobot,
    RobotInfo,
    ServoLimits,
    SimRobot,
    Spine,
    TelemetryBlock,
    WaveformCommand,
    _Run,
    stop_on_signals,
)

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
def firmware(speed: float = 4.0, **kwargs: object) -> Iterator[str]:
    """The virtual firmware on a pty, on a thread here. 4× device time: faster, and a busy host
    leaves the device's 500 ms watchdog too little wall time."""
    port = PtyPort()
    fw = VirtualFirmware(port, stiffness_plant_factory(PARAMS), speed=speed, **kwargs)  # type: ignore[arg-type]
    fw.start()
    try:
        yield port.describe()
    finally:
        fw.stop()
        port.close()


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
        assert len(blk) > 100 and blk.time_s[0] >= 0.0 and blk.time_s[-1] <= 1.0 + 0.05
        assert np.all(np.diff(blk.time_s) > 0)
        assert np.nanmax(blk.distance_m) > 0.0  # the virtual robot crawls, by its odometry
        tail = robot.stop()
        assert robot.session.state is fp.DeviceState.IDLE
        assert len(tail) == 0 or tail.time_s[0] > blk.time_s[-1]  # what came after, on the same clock
        assert robot.recover("test") is True  # a virtual device: clear and configure again
        assert robot.session.state is fp.DeviceState.IDLE


def test_a_servo_emulator_prints_its_uri_runs_until_sigterm_and_returns_130(
    capsys: pytest.CaptureFixture[str],
) -> None:
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM))
    timer.start()
    try:
        code = run_servo_emulator("dynamixel", "", PARAMS, speed=1.0, events=None)
    finally:
        timer.join()
    out = capsys.readouterr()
    assert code == 130
    assert out.out.splitlines()[0].startswith("dynamixel:/dev/pts/")
    assert out.err == "crawler: emulator stopped\n"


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


@pytest.mark.parametrize("enter", [True, False])
def test_without_odometry_the_operator_s_enter_marks_the_finish(
    monkeypatch: pytest.MonkeyPatch, enter: bool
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
                robot.start(robot.make_waveforms(amplitude_mm=5.0, frequency_hz=2.0, phase_deg=180.0))
                robot.advance(0.5)
                assert robot.finish_time_s() is None  # not pressed yet
                os.write(w, b"\n" if enter else b"")
                os.close(w)
                w = -1
                robot.advance(0.5)
                deadline = time.monotonic() + 5.0
                while enter and robot.finish_time_s() is None and time.monotonic() < deadline:
                    time.sleep(0.02)
                finish = robot.finish_time_s()
                if enter:
                    assert (
                        finish is not None and 0.4 < finish < 120.0
                    )  # pressed after 0.5 s of the run (10× clock)
                else:
                    assert finish is None  # end of input: nobody pressed Enter
                robot.stop()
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
