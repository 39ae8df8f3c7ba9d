"""The device commands: `emulate` (the virtual firmware), `info`, `drive` and `monitor`."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import IO, Any

from crawler.common import EXIT_INTERRUPTED, EXIT_OK, DeviceError, UsageError, check_schema
from crawler.common import emit as _emit
from crawler.common import open_robot_for as _open
from crawler.common import params as _params

__all__ = ["cmd_drive", "cmd_emulate", "cmd_info", "cmd_monitor"]

INFO_SETTLE_S = 0.5  # how long `info` listens before it reports: 250 samples at the host's rate


def _limits_doc(limits: Any) -> list[dict[str, float | None]] | None:
    """Each servo's limits; None for one the device does not report (an ODrive's travel)."""
    if limits is None:
        return None

    def r(x: float, digits: int) -> float | None:
        return round(x, digits) if math.isfinite(x) else None

    return [
        dict(travel_mm=r(lim.travel_mm, 2), current_a=r(lim.current_a, 3), speed_mm_s=r(lim.speed_mm_s, 1))
        for lim in limits
    ]


def _limit_text(value: float | None, unit: str, sign: str = "") -> str:
    return "not reported" if value is None else f"{sign}{value:g} {unit}"


MAX_DRIVE_S = 3600.0  # `drive`'s longest run (robot seconds)


def _flag_names(flags: Any) -> list[str]:
    return [f.name for f in type(flags) if f & flags]


def _heartbeat_doc(session: Any) -> dict[str, Any] | None:
    """How well this host kept its heartbeat, and the device watchdog it configured; None for a
    session that keeps none (a servo bus: its servos' own watchdogs, docs/servos.md)."""
    heartbeat = getattr(session, "heartbeat", None)
    if heartbeat is None:
        return None
    return {"watchdog_ms": session.watchdog_ms, **heartbeat.as_dict()}


def _servo_watchdog_doc(watchdog: Any) -> dict[str, Any]:
    """What stops the servos when this host falls silent: their watchdog's period, or why there is
    none to rely on (docs/servos.md)."""
    from hal.servo.bus import NO_WATCHDOG_WARNING

    if watchdog is None:
        return {"present": False, "period_ms": None, "meaning": NO_WATCHDOG_WARNING}
    period = None if watchdog.period_s is None else round(watchdog.period_s * 1e3, 1)
    return {"present": True, "period_ms": period, "meaning": watchdog.describe()}


def _clock_doc(clock: Any) -> dict[str, Any]:
    """The device clock's rate against the host's (the fit over the time-sync exchanges) with the
    range the exchanges' round trips allow (`ClockEstimate.drift_bounds`; null where they cannot
    bound it, or no device clock), and the best round trip."""
    lo, hi = clock.drift_bounds
    bounded = math.isfinite(lo) and math.isfinite(hi)
    return {
        "drift": round(clock.drift, 6),
        "drift_range": [float(f"{lo:.6f}"), float(f"{hi:.6f}")] if bounded else None,
        "exchanges": getattr(clock, "samples", None),
        "best_round_trip_ms": round(clock.best_rtt_s * 1e3, 3),
    }


def _clock_text(c: dict[str, Any]) -> str:
    """'1.0008 (0.9981–1.0035 from 8 exchanges)': the drift to the digits its range allows."""
    rng = c.get("drift_range")
    if not rng:
        drift = f"{c['drift']:.4f} (no steady rate fits every time-sync exchange: the device clock wanders)"
    else:
        width = max(rng[1] - rng[0], 1e-6)
        digits = max(0, min(6, 1 - math.floor(math.log10(width / 2))))
        lo, hi = (f"{x:.{digits}f}" for x in rng)
        drift = f"{c['drift']:.{digits}f} ({lo}–{hi} from {c.get('exchanges')} exchanges)"
    return f"drift {drift}, best round trip {c['best_round_trip_ms']:g} ms"


def cmd_info(args: argparse.Namespace) -> int:
    """Who is on the other end: what it had latched when we connected, its own limits beside the ones
    applied, its state now, and whether telemetry flows."""
    robot = _open(args)
    with robot:
        doc: dict[str, Any] = {
            "device": args.device,
            "info": robot.info.as_dict(),
            "limits": _limits_doc(robot.limits),
            "device_limits": _limits_doc(robot.device_limits),
        }
        session = getattr(robot, "session", None)
        if session is not None:
            time.sleep(INFO_SETTLE_S)
            at_connect = session.state_at_connect
            doc["state_at_connect"] = at_connect.name if at_connect is not None else None
            doc["faults_at_connect"] = _flag_names(session.faults_at_connect)
            doc["state"] = session.state.name
            doc["faults"] = _flag_names(session.faults)
            doc["bus_voltage_v"] = (
                round(session.bus_voltage_v, 2) if math.isfinite(session.bus_voltage_v) else None
            )
            if hasattr(session, "timing"):  # our firmware's (a servo bus reports no DeviceTiming)
                timing = session.timing
                doc["control_period_us"] = None if timing is None else timing.control_period_us
                doc["telemetry_rate_hz"] = session.telemetry_rate_hz
            doc["clock"] = _clock_doc(session.clock)
            doc["loss"] = session.loss.as_dict()
            if (heartbeat := _heartbeat_doc(session)) is not None:
                doc["heartbeat"] = heartbeat
            latency = getattr(getattr(session, "link", None), "latency_timer_ms", None)
            if latency is not None:  # a USB-serial adapter's latency timer (docs/hardware.md)
                doc["latency_timer_ms"] = latency
            facts = getattr(robot, "facts", None)
            if facts is not None:  # a servo bus: the servos' own watchdog, not a heartbeat's
                doc["servo_watchdog"] = _servo_watchdog_doc(facts.watchdog)
            received = session.loss.telemetry_received
            if not all(received):
                silent = ", ".join(str(i) for i, n in enumerate(received) if not n)
                raise DeviceError(
                    f"{args.device}: no telemetry from servo(s) {silent} within {INFO_SETTLE_S:g} s of "
                    f"configuring {session.telemetry_rate_hz} Hz (the device answers, but sends no "
                    "Telemetry: check its ConfigureTelemetry handling)"
                )

    def text(d: dict[str, Any]) -> str:
        lines = [f"{k}: {v}" for k, v in d["info"].items()]
        for key in ("limits", "device_limits"):
            if d.get(key):
                rows = "; ".join(
                    f"servo {i}: travel {_limit_text(lim['travel_mm'], 'mm', '±')}, current "
                    f"{_limit_text(lim['current_a'], 'A')}, speed {_limit_text(lim['speed_mm_s'], 'mm/s')}"
                    for i, lim in enumerate(d[key])
                )
                lines.append(f"{key.replace('_', ' ')}: {rows}")
        if (wd := d.get("servo_watchdog")) is not None:
            period = "" if wd["period_ms"] is None else f" {wd['period_ms']:g} ms"
            lines.append(f"servo watchdog: {'yes' if wd['present'] else 'none'}{period} ({wd['meaning']})")
        if (clock := d.get("clock")) is not None:
            lines.append(f"clock: {_clock_text(clock)}")
        skip = ("info", "device", "limits", "device_limits", "servo_watchdog", "clock")
        lines += [f"{k.replace('_', ' ')}: {v}" for k, v in d.items() if k not in skip]
        return "\n".join(lines)

    _emit(args, doc, text)
    return EXIT_OK


def cmd_drive(args: argparse.Namespace) -> int:
    """Run the sliders in place for a while (no trial), then stop; a bench check of the drive."""
    import numpy as np

    from hal.errors import HalError
    from hal.robot import Spine, TelemetryBlock
    from hal.signals import check_stop, stop_on_signals

    for name in ("phase", "frequency", "amplitude", "duty", "duration"):
        value = getattr(args, name)
        if not math.isfinite(value):
            raise UsageError(f"--{name} {value}: expected a finite number")
    if not 0 < args.duty < 1:
        raise UsageError(f"--duty {args.duty:g}: expected a duty factor between 0 and 1 (not either end)")
    if not 0 < args.duration <= MAX_DRIVE_S:
        raise UsageError(
            f"--duration {args.duration:g}: expected seconds above 0, at most {MAX_DRIVE_S:g} (drive keeps "
            "every sample for its summary; a longer run is a trial)"
        )
    if not args.frequency > 0:  # f = 0 is no wave: the sliders would step to a position and sit
        raise UsageError(f"--frequency {args.frequency:g}: expected a drive frequency above 0 Hz")
    if not args.amplitude > 0:
        raise UsageError(f"--amplitude {args.amplitude:g}: expected a stroke amplitude above 0 mm")
    robot = _open(args)
    try:
        cmd = robot.make_waveforms(
            amplitude_mm=args.amplitude, frequency_hz=args.frequency, phase_deg=args.phase, duty=args.duty
        )
    except HalError as exc:
        robot.close()
        raise UsageError(str(exc)) from exc
    with stop_on_signals(), robot:
        robot.place(Spine("rigid"), args.seed)
        robot.start(cmd)
        blocks = []
        t = 0.0
        while t < args.duration:
            blocks.append(robot.advance(min(0.25, args.duration - t)))
            check_stop()
            t += 0.25
        robot.stop()
    blk = TelemetryBlock.concat(blocks)
    pos = blk.position_m
    n = pos.shape[1] if len(blk) else 0
    doc = {
        "device": args.device,
        "duration_s": round(float(blk.time_s[-1]), 3) if len(blk) else 0.0,
        "samples": len(blk),
        "stroke_mm": [round(float(np.ptp(pos[:, i]) * 1e3), 3) for i in range(n)],
        "mean_abs_current_a": [round(float(np.nanmean(np.abs(blk.current_a[:, i]))), 4) for i in range(n)],
    }
    if (heartbeat := _heartbeat_doc(getattr(robot, "session", None))) is not None:
        doc["heartbeat"] = heartbeat
    _emit(args, doc, lambda d: "\n".join(f"{k.replace('_', ' ')}: {v}" for k, v in d.items()))
    return EXIT_OK


def cmd_monitor(args: argparse.Namespace) -> int:
    """Print the device's state and telemetry without moving anything (with --json: JSON lines)."""
    from hal.signals import check_stop, stop_on_signals

    robot = _open(args)
    session = getattr(robot, "session", None)
    if session is None:
        robot.close()
        raise UsageError(
            f"monitor --device {args.device}: the in-process sim has no device to watch; give a device "
            "URI (serial:, can:, a servo family's), e.g. an emulator's"
        )
    end = time.monotonic() + args.duration
    with stop_on_signals(), robot:
        # What the device had latched when we connected (opening clears it, as for every command):
        # a watchdog trip or a fault must not read as "faults=none" (crawler info shows it too).
        state = session.state_at_connect
        at_connect = {
            "state_at_connect": state.name if state is not None else None,
            "faults_at_connect": _flag_names(session.faults_at_connect),
        }
        if not args.json:
            found, faults = at_connect["state_at_connect"] or "unknown", at_connect["faults_at_connect"]
            latched = " (latched; cleared on connect)" if faults else ""
            print(f"at connect: {found} faults={','.join(faults) or 'none'}{latched}", flush=True)
        while time.monotonic() < end:
            time.sleep(0.2)
            check_stop()
            frames = session.take_telemetry()
            have = len(frames.time_s) > 0
            servos = range(frames.position_m.shape[1]) if have else range(0)
            if args.json:
                line = {
                    "time_s": round(time.time(), 3),
                    "state": session.state.name,
                    "faults": _flag_names(session.faults),
                    "bus_voltage_v": round(session.bus_voltage_v, 2)
                    if math.isfinite(session.bus_voltage_v)
                    else None,
                    "position_mm": [round(float(frames.position_m[-1, i]) * 1e3, 2) for i in servos],
                    "current_a": [round(float(frames.current_a[-1, i]), 3) for i in servos],
                    "samples": len(frames.time_s),
                    **at_connect,
                }
                check_schema("monitor", line)
                print(json.dumps(line), flush=True)
                continue
            last = (
                " ".join(
                    f"x{i}={frames.position_m[-1, i] * 1e3:+.2f}mm i{i}={frames.current_a[-1, i]:+.3f}A"
                    for i in servos
                )
                or "no telemetry"
            )
            print(
                f"{session.state.name:<8} faults={','.join(_flag_names(session.faults)) or 'none'} "
                f"{session.bus_voltage_v:.2f}V {last}",
                flush=True,
            )
    return EXIT_OK


def _open_events(path: str | None) -> IO[str] | None:
    if not path:
        return None
    try:
        return open(path, "a", encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"--events {path}: cannot write it ({exc.strerror or exc})") from None


def _maxima(text: str | None) -> tuple[float, float, float] | None:
    if not text:
        return None
    try:
        travel, current, speed = (float(x) for x in text.split(","))
    except ValueError:
        raise UsageError(
            f"--maxima {text!r}: expected TRAVEL_MM,CURRENT_A,SPEED_MM_S, e.g. 15,3,400"
        ) from None
    if not all(math.isfinite(v) and v > 0 for v in (travel, current, speed)):
        raise UsageError(f"--maxima {text!r}: every limit must be a positive number")
    from hal.firmware.virtual_firmware import DEFAULT_MAXIMA

    # the virtual firmware's plant is one crawler: a firmware may allow less than it can, not more
    asked = {"travel": travel, "current": current, "speed": speed}
    over = [
        f"{name} {v:g} > {top:g}"
        for (name, v), top in zip(asked.items(), DEFAULT_MAXIMA, strict=True)
        if v > top
    ]
    if over:
        tops = ",".join(f"{v:g}" for v in DEFAULT_MAXIMA)
        raise UsageError(f"--maxima {text!r}: at most {tops}, the virtual firmware's own ({'; '.join(over)})")
    return travel, current, speed


def _servo_kind(args: argparse.Namespace) -> tuple[str, str]:
    """(kind, spec) of `--kind KIND [SPEC]`, `--dynamixel [SPEC]` or `--odrive SPEC`; UsageError
    naming a kind no installed family declares, or one whose family has no emulator."""
    from hal.servo.registry import backend_for, backend_kinds

    if args.kind is None:
        return ("dynamixel", args.dynamixel) if args.dynamixel is not None else ("odrive", args.odrive)
    if len(args.kind) > 2:
        raise UsageError(f"--kind {' '.join(args.kind)}: expected KIND and at most one SPEC")
    kind, spec = args.kind[0], (args.kind[1] if len(args.kind) == 2 else "")
    backend = backend_for(kind)
    if backend is None:
        raise UsageError(f"--kind {kind}: no servo family {kind!r}; installed: {', '.join(backend_kinds())}")
    if backend.make_emulator is None:
        raise UsageError(f"--kind {kind}: the {kind} family has no emulator")
    return kind, spec


def _emulate_servos(args: argparse.Namespace, speed: float) -> int:
    from crawler.wiring import run_servo_emulator
    from hal.errors import DeviceUriError

    kind, spec = _servo_kind(args)
    events = _open_events(args.events)
    try:
        return run_servo_emulator(kind, spec, _params(args), speed=speed, events=events)
    except (DeviceUriError, ValueError, OSError) as exc:
        raise UsageError(str(exc)) from exc
    finally:
        if events is not None:
            events.close()


def cmd_emulate(args: argparse.Namespace) -> int:
    """The virtual firmware on a pty, TCP port or CAN bus, until killed (exit 130 on Ctrl-C/SIGTERM)."""
    import os
    import threading

    from crawler.wiring import make_device_port, stiffness_plant_factory
    from hal.errors import DeviceUriError
    from hal.firmware.device_ports import parse_faults
    from hal.firmware.virtual_firmware import DEFAULT_MAXIMA, VirtualFirmware
    from hal.signals import stop_on_signals

    try:
        faults = parse_faults(args.faults or "")
        speed = float("inf") if args.speed == "max" else float(args.speed)
        if not speed > 0:
            raise ValueError
    except DeviceUriError as exc:
        raise UsageError(str(exc)) from exc
    except ValueError:
        raise UsageError(f"--speed {args.speed!r}: expected a positive number or 'max'") from None
    if any(getattr(args, key, None) is not None for key in ("dynamixel", "odrive", "kind")):
        return _emulate_servos(args, speed)  # off-the-shelf servos (hal.servo.registry)
    if args.tcp is not None:
        _, _, port_text = args.tcp.rpartition(":")
        if port_text.isdigit() and not 0 <= int(port_text) <= 65535:
            raise UsageError(f"--tcp {args.tcp}: the port must be 0–65535 (0 picks a free one)")
    if args.serial and Path(args.serial).parent != Path() and not Path(args.serial).parent.is_dir():
        raise UsageError(f"--serial {args.serial}: no folder {Path(args.serial).parent}")
    maxima = _maxima(args.maxima)
    if args.finish_line is not None and not (math.isfinite(args.finish_line) and args.finish_line > 0):
        raise UsageError(f"--finish-line {args.finish_line:g}: a distance ahead of the start, in mm (> 0)")
    params = _params(args)
    events = _open_events(args.events)  # before the port exists: a bad --events changes nothing
    try:
        port = make_device_port(serial=args.serial, tcp=args.tcp, can_spec=args.can, faults=faults)
    except (DeviceUriError, OSError, OverflowError) as exc:
        if events is not None:
            events.close()
        raise UsageError(str(exc)) from exc
    firmware = VirtualFirmware(
        port,
        stiffness_plant_factory(params),
        speed=speed,
        events=events,
        on_die=lambda: os._exit(3),
        odometry=not args.no_odometry,
        finish_line_mm=args.finish_line,
        maxima=maxima or DEFAULT_MAXIMA,
    )
    stop = threading.Event()
    try:
        # SIGTERM is an interrupt from before the URI is printed: a supervisor may stop us as soon
        # as it has read it, and must then get 130 (port closed), not death by the signal.
        with stop_on_signals():
            print(port.describe(), flush=True)
            firmware.run(stop)
    except KeyboardInterrupt:
        print("crawler: emulator stopped", file=sys.stderr)
        return EXIT_INTERRUPTED  # like every other command interrupted by Ctrl-C or SIGTERM
    finally:
        port.close()
        if events is not None:
            events.close()
    return EXIT_OK
