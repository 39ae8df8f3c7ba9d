"""The handshake and the exchange of commands: what the device says it is (DeviceInfo, DeviceLimits) and
the suite's setup, a retried command answered once, acked commands answered within 10 ms, and the
answers to what a device does not expect (bad frames, unknown ids, bad commands).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

import firmware_protocol as fp
from hal.conformance.context import (
    ACK_LIMIT_S,
    MAX_GAP_SAMPLES,
    PHASE_LIMIT_DEG,
    STATUS_HZ,
    TELEMETRY_FALLBACK_HZ,
    Context,
    F,
    Outcome,
    S,
    Wave,
    ms,
    wrap_deg,
)
from hal.conformance.host import HostDemand
from hal.conformance.trace import fit_phases

__all__ = ["check_acked_latency", "check_garbage", "check_handshake", "check_retry"]


def check_handshake(c: Context) -> Outcome:
    """GetInfo → DeviceInfo (version, schema, servo count), DeviceTiming (a control period the spec
    allows), then one DeviceLimits per servo, in that order; a Status out of BOOT carrying the schema;
    then the session setup every host makes is accepted."""
    p = c.probe
    limit = (
        f"v{fp.PROTOCOL_VERSION}, schema 0x{fp.SCHEMA_HASH:04X}, DeviceTiming 500–2000 µs dividing 10 ms, "
        "then one DeviceLimits per servo, setup Acked"
    )
    mark = p.mark()
    info_rx = None
    for _ in range(3):
        p.send(fp.GetInfo())
        info_rx = p.wait_for(lambda m: isinstance(m, fp.DeviceInfo), 0.5, mark)
        if info_rx is not None:
            break
    if info_rx is None or not isinstance(info_rx.msg, fp.DeviceInfo):
        c.abort = "no DeviceInfo from the device"
        return Outcome(False, "no DeviceInfo", limit, detail="no answer to 3 GetInfo (0.5 s each)")
    info = info_rx.msg
    c.info = info
    time.sleep(0.1)
    after = p.since(mark)
    i = next(j for j, rx in enumerate(after) if rx is info_rx)
    servos: list[int] = []
    problems = []
    for rx in after[i + 1 :]:
        if isinstance(rx.msg, fp.DeviceInfo):
            break
        if isinstance(rx.msg, fp.DeviceTiming) and c.timing is None:
            c.timing = rx.msg
            if servos:
                problems.append(
                    "DeviceTiming after a DeviceLimits (DeviceInfo, DeviceTiming, then the limits)"
                )
        if isinstance(rx.msg, fp.DeviceLimits):
            servos.append(rx.msg.servo)
            c.limits[rx.msg.servo] = rx.msg
    if c.timing is None:
        problems.append("no DeviceTiming after DeviceInfo")
    elif 10_000 % c.timing.control_period_us:
        problems.append(f"control period {c.timing.control_period_us} µs does not divide 10,000 µs")
    if info.protocol_version != fp.PROTOCOL_VERSION:
        problems.append(f"protocol v{info.protocol_version}")
    if info.schema_hash != fp.SCHEMA_HASH:
        problems.append(f"schema 0x{info.schema_hash:04X}")
    if problems:
        c.abort = "the device speaks another protocol"
    if sorted(servos) != list(range(info.servo_count)):
        problems.append(f"DeviceLimits for servos {servos}, expected one each for 0..{info.servo_count - 1}")
        if not all(s in c.limits for s in range(info.servo_count)):
            c.abort = c.abort or "the device's limits are unknown"
    for s, lim in sorted(c.limits.items()):
        if min(lim.travel_mm, lim.current_a, lim.speed_mm_s) <= 0:
            problems.append(f"servo {s} DeviceLimits has a zero maximum")
    status = p.wait_for(lambda m: isinstance(m, fp.Status) and m.state != S.BOOT, 1.5, mark)
    if status is None or not isinstance(status.msg, fp.Status):
        problems.append("no Status out of BOOT within 1.5 s")
    else:
        # the RESET bit, before the setup's ClearFault: no host has cleared it since the device booted
        c.reset_at_connect = bool(status.msg.faults & fp.FaultFlags.RESET)
        if status.msg.schema_hash != fp.SCHEMA_HASH:
            problems.append(f"Status carries schema 0x{status.msg.schema_hash:04X}")
    if c.abort is None:
        problems += _setup(c)
    caps = "|".join(f.name or "?" for f in fp.Capability if f & info.capabilities) or "none"
    lims = "; ".join(
        f"servo {s}: {v.travel_mm:g} mm, {v.current_a:g} A, {v.speed_mm_s:g} mm/s"
        for s, v in sorted(c.limits.items())
    )
    period = "no DeviceTiming" if c.timing is None else f"dt {c.timing.control_period_us} µs"
    measured = f"v{info.protocol_version}, schema 0x{info.schema_hash:04X}, {info.servo_count} servos"
    measured += f", {period}, {caps}"
    detail = f"firmware {info.firmware_major}.{info.firmware_minor}.{info.firmware_patch}; limits {lims}" + (
        "; " + "; ".join(problems) if problems else ""
    )
    return Outcome(not problems, measured, limit, detail=detail)


def _setup(c: Context) -> list[str]:
    """What every host does after the handshake; the refusals, if any."""
    p, o = c.probe, c.opts
    p.heartbeat(True)
    p.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
    answers = [p.command(fp.ClearFault, o.ack_wait_s)]
    answers += [c.configure_limits(s) for s in range(c.n)]  # at the device's own maxima
    answers.append(p.command(fp.ConfigureWatchdog, o.ack_wait_s, timeout_ms=500))
    if c.timing is not None and not 10_000 % c.timing.control_period_us:
        # the highest rate of at most the asked one that the reported period allows
        rates: tuple[int, ...] = (fp.telemetry_rate_for(c.timing.control_period_us, o.telemetry_rate_hz),)
    else:  # no period reported (the handshake fails): the highest the device accepts
        rates = (o.telemetry_rate_hz, *(r for r in TELEMETRY_FALLBACK_HZ if r < o.telemetry_rate_hz))
    for rate in rates:
        mark = p.mark()
        tel = p.command(
            fp.ConfigureTelemetry,
            o.ack_wait_s,
            rate_hz=rate,
            servo_mask=fp.ALL_SERVOS,
            status_rate_hz=STATUS_HZ,
        )
        c.telemetry_hz = rate
        if not tel.nack(fp.NackCode.BAD_VALUE, 1):  # refused only as not dividing its control rate
            break
    answers.append(tel)
    c.telemetry_ack_mark = mark
    p.sync_now(5)
    travel = min(c.limits[s].travel_mm for s in range(c.n))
    speed = min(c.limits[s].speed_mm_s for s in range(c.n))
    amplitude = round(max(0.2, min(5.0, 0.3 * travel)), 2)
    frequency = min(2.0, 0.5 * speed / (2 * math.pi * amplitude))
    phases = tuple((150.0 * s) % 360.0 for s in range(c.n))
    # No coupling: a phase wrong at the start then stays wrong, where coupling would hide it in a cycle.
    c.wave = Wave(amplitude, round(frequency, 3), 20.0, 0.0, phases)
    problems = [f"setup {a.describe()}" for a in answers if not a.acked]
    if not p.wait_state({S.IDLE}, 3.0):
        problems.append("the device did not reach IDLE after Stop and ClearFault")
    return problems


def check_retry(c: Context) -> Outcome:
    """ConfigureTelemetry sent twice byte for byte: answered both times, acted on once (acting again
    would restart telemetry at sample 0 with a SampleClock); the same command with a new seq is
    acted on (so the test can see acting)."""
    p, o = c.probe, c.opts
    c.recover_idle()
    fields = dict(rate_hz=c.telemetry_hz, servo_mask=fp.ALL_SERVOS, status_rate_hz=STATUS_HZ)
    cmd = fp.ConfigureTelemetry(seq=p.next_seq(), **fields)
    first = p.resend(cmd, o.ack_wait_s)
    time.sleep(0.2)
    mark = p.mark()
    retry = p.resend(cmd, o.ack_wait_s)
    time.sleep(0.2)
    restarted = [
        rx for rx in p.since(mark) if isinstance(rx.msg, fp.SampleClock) and rx.msg.sample_index == 0
    ]
    answers = p.replies_to(cmd)
    mark2 = p.mark()
    fresh = p.command(fp.ConfigureTelemetry, o.ack_wait_s, **fields)
    time.sleep(0.1)
    fresh_acted = any(
        isinstance(rx.msg, fp.SampleClock) and rx.msg.sample_index == 0 for rx in p.since(mark2)
    )
    c.telemetry_ack_mark = mark2
    problems = []
    if not first.acked:
        problems.append(f"first send: {first.describe()}")
    if not retry.acked:
        problems.append(f"retry: {retry.describe()}")
    if restarted:
        problems.append("the retry was acted on again (telemetry restarted at sample 0)")
    if answers != 2:
        problems.append(f"{answers} answers to two sends")
    if not fresh.acked or not fresh_acted:
        problems.append(f"a new seq was not acted on ({fresh.describe()}, restart seen: {fresh_acted})")
    measured = (
        f"retry {retry.describe()} in {ms(retry.latency_s)}; acted again: {'yes' if restarted else 'no'}"
    )
    return Outcome(
        not problems,
        measured,
        "answered again, acted on once",
        detail="; ".join(problems) or f"{answers} answers",
    )


def check_acked_latency(c: Context) -> Outcome:
    """Every acked command the suite sent (and a burst of the harmless ones in IDLE) answered, the
    99th percentile within 10 ms plus the host allowance."""
    p, o = c.probe, c.opts
    c.recover_idle()
    missed: dict[int, int] = {}
    w = c.wave
    for r in range(o.latency_rounds):
        s = r % c.n
        lim = c.limits[s]
        cmds: list[tuple[type[fp.Message], dict[str, object]]] = [
            (fp.ClearFault, {}),
            (fp.ConfigureWatchdog, {"timeout_ms": 500}),
            (
                fp.ConfigureLimits,
                {
                    "servo": s,
                    "travel_mm": lim.travel_mm,
                    "current_a": lim.current_a,
                    "speed_mm_s": lim.speed_mm_s,
                },
            ),
        ]
        if w is not None:
            cmds.append(
                (
                    fp.StageWaveform,
                    {
                        "servo": s,
                        "amplitude_mm": w.amplitude_mm,
                        "frequency_hz": w.frequency_hz,
                        "phase_deg": w.phases_deg[s % len(w.phases_deg)],
                    },
                )
            )
            cmds.append(
                (
                    fp.StageShape,
                    {
                        "servo": s,
                        "offset_mm": 0.0,
                        "duty": 0.5,
                        "coupling_per_s": w.coupling_per_s,
                        "alpha_per_s": w.alpha_per_s,
                    },
                )
            )
        for kind, fields in cmds:
            if missed.get(kind.ID, 0) >= 2:
                continue  # it does not answer this one: no need to wait for it again
            ans = p.command(kind, o.ack_wait_s, **fields)
            if ans.reply is None:
                missed[kind.ID] = missed.get(kind.ID, 0) + 1
    answers = list(p.answers)
    lat = np.array([a.latency_s for a in answers if a.latency_s is not None])
    missing: dict[str, int] = {}
    for a in answers:
        if a.reply is None:
            name = f"{type(a.command).__name__} (0x{a.command.ID:02X})"
            missing[name] = missing.get(name, 0) + 1
    acked_ids = {m.ID for m in fp.MESSAGES if m.ACKED}
    if not c.caps & fp.Capability.PLANT_RESET:
        acked_ids.discard(fp.ResetPlant.ID)
    unexercised = sorted(acked_ids - {a.command.ID for a in answers})
    limit_s = ACK_LIMIT_S + o.host_allowance_s
    p50, p99, worst = (
        (float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), float(lat.max()))
        if len(lat)
        else (math.nan,) * 3
    )
    passed = not missing and len(lat) > 0 and p99 <= limit_s
    # each answer over the limit (or none in the wait) is the host's doing only if the host stalled
    # by the excess between that command's send and its answer
    host = None
    if not passed and len(lat):
        host = HostDemand(
            events=tuple(
                (a.sent_s, a.sent_s + (o.ack_wait_s if a.latency_s is None else a.latency_s),
                 o.ack_wait_s if a.latency_s is None else a.latency_s - limit_s)
                for a in answers
                if a.latency_s is None or a.latency_s > limit_s
            )
        )  # fmt: skip
    detail = f"{len(answers)} commands, p50 {ms(p50)}, p99 {ms(p99)}, max {ms(worst)}"
    if missing:
        detail += "; never answered: " + ", ".join(f"{k} ×{v}" for k, v in missing.items())
    if unexercised:
        detail += "; not exercised: " + ", ".join(f"0x{i:02X}" for i in unexercised)
    detail += f"; limit = the spec's 10 ms + {o.host_allowance_s * 1e3:g} ms host allowance"
    return Outcome(
        passed,
        round(p99 * 1e3, 3) if len(lat) else None,
        f"p99 ≤ {limit_s * 1e3:g} ms, none unanswered",
        unit="ms",
        detail=detail,
        host=host,
    )


Battery = list[tuple[str, Callable[[], float], tuple[int, int, int, int] | None]]


def _garbage_battery(c: Context) -> tuple[Battery, Battery]:
    """The intact frames a device must refuse or drop (setting no COMM), then (serial) the framing
    errors (setting COMM): each with the Nack it is owed, if any."""
    """(what, send it, the Nack expected as (command_id, seq, error, detail) or None for silence)."""
    from cobs import cobs

    p = c.probe
    serial = hasattr(p.link, "port")
    shape = bytearray(
        fp.StageShape(
            seq=0x45, servo=0, offset_mm=0.0, duty=0.5, coupling_per_s=10.0, alpha_per_s=10.0
        ).encode()
    )
    shape[4] = 0  # duty raw 0: below its range (field 3)
    wave = bytearray(
        fp.StageWaveform(seq=0x46, servo=0, amplitude_mm=1.0, frequency_hz=1.0, phase_deg=0.0).encode()
    )
    wave[1] = 9  # servo 9: above its range (field 1)
    unknown = fp.NackCode.UNKNOWN_COMMAND
    bad = fp.NackCode.BAD_VALUE
    items: Battery = []
    framing: Battery = []
    if serial:
        body = bytes((fp.ConfigureWatchdog.ID,)) + fp.ConfigureWatchdog(seq=0x47, timeout_ms=10).encode()
        bad_crc = cobs.encode(body + ((fp.crc16(body) ^ 0x0101).to_bytes(2, "little"))) + b"\x00"
        framing += [
            (
                "an over-long frame",
                lambda: p.send_raw(0, b"", serial_bytes=bytes(range(1, 60)) + b"\x00"),
                None,
            ),
            ("a bad CRC", lambda: p.send_raw(0, b"", serial_bytes=bad_crc), None),
            ("bad COBS", lambda: p.send_raw(0, b"", serial_bytes=b"\x07\x01\x02\x00"), None),
        ]
        items.append(
            ("a device → host id", lambda: p.send_raw(fp.Ack.ID, b"\x33\x00"), (fp.Ack.ID, 0x33, unknown, 0))
        )
    else:
        items.append(
            ("a device → host id (ignored on CAN)", lambda: p.send_raw(fp.Ack.ID, b"\x33\x00"), None)
        )
    items += [
        ("unknown id 0x40", lambda: p.send_raw(0x40, b"\x77\x01"), (0x40, 0x77, unknown, 0)),
        ("unknown id 0x7F, empty", lambda: p.send_raw(0x7F, b""), (0x7F, 0, unknown, 0)),
        (
            "StageWaveform of 3 bytes",
            lambda: p.send_raw(fp.StageWaveform.ID, b"\x44\x00\x00"),
            (fp.StageWaveform.ID, 0x44, bad, 0xFF),
        ),
        (
            "StageShape duty out of range",
            lambda: p.send_raw(fp.StageShape.ID, bytes(shape)),
            (fp.StageShape.ID, 0x45, bad, 3),
        ),
        (
            "StageWaveform servo out of range",
            lambda: p.send_raw(fp.StageWaveform.ID, bytes(wave)),
            (fp.StageWaveform.ID, 0x46, bad, 1),
        ),
        (
            "ConfigureWatchdog 9 ms (the range is 10–10,000)",
            lambda: p.send_raw(fp.ConfigureWatchdog.ID, bytes((0x48,)) + (9).to_bytes(2, "little")),
            (fp.ConfigureWatchdog.ID, 0x48, bad, 1),
        ),
        (
            "ConfigureWatchdog 10,001 ms",
            lambda: p.send_raw(fp.ConfigureWatchdog.ID, bytes((0x49,)) + (10001).to_bytes(2, "little")),
            (fp.ConfigureWatchdog.ID, 0x49, bad, 1),
        ),
        ("Heartbeat of 2 bytes (unacked: dropped)", lambda: p.send_raw(fp.Heartbeat.ID, b"\x01\x02"), None),
    ]
    return items, framing


def check_garbage(c: Context) -> Outcome:
    """While the oscillator runs: garbage, bad CRC, bad COBS, unknown and device → host ids, bad
    lengths and out-of-range fields. Each answered exactly as the spec says (or not at all), and the
    oscillator undisturbed: no sample lost, OSCILLATING throughout, the phases of the commanded waves
    in the cycle after equal to those in the cycle before (≤ 0.5°); on serial, the bad frames set
    the fault bit COMM (cleared by a ClearFault just before)."""
    p = c.probe
    assert c.wave is not None
    run = c.ensure_running(settled_s=0.3)
    if run is None:
        return Outcome(False, None, "", detail="the oscillator did not start")
    period_s = 1.0 / c.wave.frequency_hz
    serial = hasattr(p.link, "port")
    if serial:  # ClearFault while RUNNING clears COMM (and RESET), so that the bad frames set it anew
        p.command(fp.ClearFault, c.opts.ack_wait_s)
    c.sleep_until_device(run.t0_s + period_s + 0.05)
    t_before = p.device_now_s()
    mark = p.mark()
    expected: list[tuple[int, int, int, int]] = []
    silent = []
    intact, framing = _garbage_battery(c)
    comm_early = None
    for i, (what, send, nack) in enumerate([*intact, *framing]):
        if i == len(intact) and serial:  # the intact frames alone must set no COMM
            time.sleep(0.05)
            comm_early = p.fresh_status()
        send()
        if nack is None:
            silent.append(what)
        else:
            expected.append(nack)
        time.sleep(0.01)
    t_after = p.device_now_s()
    time.sleep(period_s + 0.15)
    rxs = p.since(mark)
    got = [
        (rx.msg.command_id, rx.msg.seq, int(rx.msg.error), rx.msg.detail)
        if isinstance(rx.msg, fp.Nack)
        else (rx.msg.command_id, rx.msg.seq, -1, -1)
        for rx in rxs
        if isinstance(rx.msg, fp.Ack | fp.Nack)
    ]
    problems = []
    missing = [e for e in expected if e not in got]
    extra = [g for g in got if g not in expected]
    for cid, seq, err, det in missing:
        problems.append(f"no Nack {fp.NackCode(err).name} detail {det} seq {seq} for id 0x{cid:02X}")
    for cid, seq, err, det in extra:
        kind = "Ack" if err < 0 else f"Nack {fp.NackCode(err).name} detail {det}"
        problems.append(f"unexpected {kind} id 0x{cid:02X} seq {seq}")
    full = c.trace(run.mark)
    before = full.between(t_before - period_s, t_before)
    after = full.between(t_after + 0.02, t_after + 0.02 + period_s)
    span = full.between(t_before - period_s, t_after + 0.02 + period_s)
    ph0, _ = fit_phases(before, run.t0_s, c.wave.frequency_hz, c.wave.alpha_per_s)
    ph1, _ = fit_phases(after, run.t0_s, c.wave.frequency_hz, c.wave.alpha_per_s)
    shift = max((abs(wrap_deg(a - b)) for a, b in zip(ph1, ph0, strict=True)), default=math.nan)
    if not shift <= PHASE_LIMIT_DEG:
        problems.append(f"the phase moved by {shift:.2f}°")
    gaps = span.longest_gap
    if max(gaps, default=0) > MAX_GAP_SAMPLES or len(span.k) == 0:
        problems.append(f"telemetry stopped: gaps of {gaps} samples")
    not_osc = [int(np.sum(span.lacks(s, F.OSCILLATING))) for s in range(c.n)]
    if any(not_osc):
        problems.append(f"samples without OSCILLATING {not_osc}")
    states = {S(rx.msg.state).name for rx in rxs if isinstance(rx.msg, fp.Status)}
    if states - {"RUNNING"}:
        problems.append(f"states seen {sorted(states)}")
    if comm_early is not None and comm_early.faults & fp.FaultFlags.COMM:
        problems.append("the COMM bit set by intact frames (a wrong length or value is not a framing error)")
    comm = [rx for rx in rxs if isinstance(rx.msg, fp.Status) and rx.msg.faults & fp.FaultFlags.COMM]
    if serial and not comm:
        problems.append(
            "no Status with the fault bit COMM after the bad frames (informational, but the spec's)"
        )
    # one Fault COMM as the bit is set by the framing errors (serial), none for intact frames (CAN)
    comm_faults = [rx.msg for rx in rxs if isinstance(rx.msg, fp.Fault) and rx.msg.code == fp.FaultCode.COMM]
    want = 1 if serial else 0
    if len(comm_faults) != want:
        problems.append(
            f"{len(comm_faults)} Fault COMM for the bad frames ({want} expected: one as the COMM bit is "
            "set, not one per frame; intact frames of a wrong length or value set no COMM)"
        )
    elif comm_faults and (comm_faults[0].servo != 0xFF or comm_faults[0].value < 1):
        problems.append(
            f"Fault COMM servo {comm_faults[0].servo} value {comm_faults[0].value} "
            "(0xFF, ≥ 1: the bad frames since boot)"
        )
    return Outcome(
        not problems,
        f"{len(expected) - len(missing)}/{len(expected)} Nacks as specified, "
        f"{len(extra)} unexpected answers; "
        f"phase moved {shift:.3f}°",
        f"every answer as the spec says, {len(silent)} silent; "
        f"oscillator undisturbed (≤ {PHASE_LIMIT_DEG}°, no loss)",
        detail="; ".join(problems),
    )
