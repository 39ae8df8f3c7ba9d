"""The conformance suite: grades any device that claims to speak the firmware protocol, check by
check, at the frame level (`crawler conformance --device URI`; docs/conformance.md lists the checks).

    from hal.conformance import run_suite
    report = run_suite("serial:/dev/ttyUSB0")
    for result in report.checks: print(result.name, result.passed, result.measured)

It needs no VIRTUAL capability: only the ResetPlant check needs PLANT_RESET (skipped otherwise),
and each check that needs a capability (OSCILLATOR, DIRECT_SETPOINT, ODOMETRY) is skipped, with the
reason, on a device that does not advertise it.
"""

from __future__ import annotations

import bisect
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import firmware_protocol as fp
from hal.conformance.checks import CHECKS
from hal.conformance.context import Check, Context, Outcome, SuiteOptions
from hal.conformance.host import LONG_STALL_S, NO_STALLS, HostMonitor, HostStalls
from hal.conformance.probe import Probe
from hal.errors import DeviceUriError, LinkError
from hal.firmware.links import Link, open_link
from hal.uri import parse_device_uri

__all__ = ["CHECKS", "CheckResult", "Report", "SuiteOptions", "Verdict", "check_names", "run_suite"]

Verdict = Literal["conforms", "inconclusive", "does not conform"]


@dataclass(frozen=True, slots=True)
class CheckResult:
    """One check's verdict: its measured figure beside its limit, and the spec section it enforces."""

    name: str
    passed: bool
    measured: float | int | str | None
    limit: str
    section: str
    unit: str = ""
    skipped: bool = False
    detail: str = ""
    duration_s: float = 0.0
    inconclusive: bool = False  # failed, by no more than the host itself lost while it ran
    host: HostStalls = NO_STALLS  # what the host lost over the window the check was judged on

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "passed": self.passed,
            "measured": self.measured,
            "limit": self.limit,
            "section": self.section,
            "unit": self.unit,
            "skipped": self.skipped,
            "detail": self.detail,
            "duration_s": round(self.duration_s, 3),
            "inconclusive": self.inconclusive,
            "host_stall": self.host.as_dict(),
        }


@dataclass(slots=True)
class Report:
    """Every check's result; the device passes when none failed (skipped checks do not fail it)."""

    device: str
    checks: list[CheckResult] = field(default_factory=list)
    info: dict[str, Any] | None = None
    host: dict[str, Any] = field(default_factory=dict)  # HostMonitor.summary() over the whole run
    telemetry_rate_hz: int | None = None  # the rate the checks ran at (below the asked one if refused)
    asked_telemetry_rate_hz: int | None = None  # SuiteOptions.telemetry_rate_hz

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.passed for c in self.checks)

    @property
    def verdict(self) -> Verdict:
        """ "conforms" when every check passed; "inconclusive" when the only failures are timing
        checks the host was too busy to time; "does not conform" otherwise."""
        if self.passed:
            return "conforms"
        if self.checks and all(c.passed or c.inconclusive for c in self.checks):
            return "inconclusive"
        return "does not conform"

    def result(self, name: str) -> CheckResult:
        return next(c for c in self.checks if c.name == name)

    def as_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "verdict": self.verdict,
            "device": self.device,
            "info": self.info,
            "host": self.host,
            "telemetry_rate_hz": self.telemetry_rate_hz,
            "asked_telemetry_rate_hz": self.asked_telemetry_rate_hz,
            "checks": [c.as_dict() for c in self.checks],
        }


def check_names() -> list[str]:
    return [c.name for c in CHECKS]


def _run_one(check: Check, ctx: Context) -> CheckResult:
    t0 = time.monotonic()
    out = _outcome(check, ctx)
    t1 = time.monotonic()
    window = out.window or (t0, t1)
    stalls = ctx.host.stalls(*window) if ctx.host is not None else NO_STALLS
    inconclusive = (
        not out.passed
        and not out.skipped
        and out.host is not None
        and ctx.host is not None
        and out.host.explained_by(ctx.host, window)
    )
    detail = out.detail
    if inconclusive:
        assert out.host is not None
        detail = (
            f"inconclusive: the host itself stalled {stalls.worst_s * 1e3:.1f} ms at worst, "
            f"{stalls.total_s * 1e3:.1f} ms in stalls of {LONG_STALL_S * 1e3:g} ms or more, while this was "
            "measured, and this failure takes "
            f"{out.host.need_s * 1e3:.1f} ms of host stall to cause; rerun on a quiet host. {detail}"
        )
    elif not out.passed and not out.skipped:
        excuse = _host_excuse(ctx, window)
        if excuse:
            inconclusive = True
            detail = f"inconclusive: {excuse}; rerun on a quiet host. {detail}"
    return CheckResult(
        check.name,
        out.passed,
        out.measured,
        out.limit,
        check.section,
        out.unit,
        out.skipped,
        detail,
        t1 - t0,
        inconclusive,
        stalls,
    )


def _host_excuse(ctx: Context, window: tuple[float, float]) -> str:
    """Why a failure the host monitor does not explain is still the host's doing, or "": a watchdog
    the suite did not mean to trip (its heartbeat not paused), tripped after this host sent no
    Heartbeat for as long as the device says it waited."""
    p = ctx.probe
    for rx in p.since(p.mark_at(window[0])):
        if rx.host_s > window[1]:
            break
        if isinstance(rx.msg, fp.Fault) and rx.msg.code == fp.FaultCode.WATCHDOG:
            i = bisect.bisect_right(p.heartbeats_sent, rx.host_s)  # the last Heartbeat before it
            if i == 0 or p.paused_between(p.heartbeats_sent[i - 1], rx.host_s):
                continue  # the suite stopped the heartbeat itself: the trip it meant
            gap = rx.host_s - p.heartbeats_sent[i - 1]
            # the gap the device measured (ms), never below the shortest timeout the suite sets
            waited = max(rx.msg.value / 1000, ctx.opts.watchdog_ms / 1000)
            if gap + 2 * p.heartbeat_period_s >= waited:
                return (
                    f"the device's watchdog tripped, as it must, after {waited * 1e3:.0f} ms without a "
                    f"Heartbeat, and this host had sent none for {gap * 1e3:.0f} ms when the Fault came"
                )
    return ""


def _outcome(check: Check, ctx: Context) -> Outcome:
    missing = check.needs & ~ctx.caps if ctx.info is not None else fp.Capability(0)
    if ctx.abort is not None:
        out = Outcome(False, None, "", detail=f"not run: {ctx.abort}")
    elif missing:
        names = "|".join(f.name or "?" for f in fp.Capability if f & missing)
        out = Outcome(True, None, "", detail=f"skipped: the device does not advertise {names}", skipped=True)
    else:
        try:
            out = check.run(ctx)
        except LinkError as exc:
            ctx.abort = f"the link failed: {exc}"
            out = Outcome(False, None, "", detail=str(exc))
        except (
            Exception
        ) as exc:  # a device can send anything: a check that chokes on it fails, the suite goes on
            out = Outcome(False, None, "", detail=f"{type(exc).__name__}: {exc}")
    return out


def run_on_link(
    link: Link,
    options: SuiteOptions | None = None,
    *,
    only: Sequence[str] | None = None,
    on_result: Callable[[CheckResult], None] | None = None,
    name: str = "",
    on_progress: Callable[[str], None] | None = None,
) -> Report:
    """Run the checks (all, or the handshake and those named in `only`) over an open link; the
    link is closed at the end, the device left stopped, quiet and IDLE where it can be.
    `on_result` gets each result as it comes, `on_progress` a line on a long wait (the soak)."""
    opts = options or SuiteOptions()
    probe = Probe(link, heartbeat_period_s=opts.heartbeat_period_s)
    host = HostMonitor().start()
    ctx = Context(probe, opts, host=host, on_progress=on_progress)
    report = Report(name or link.name)
    wanted = set(only or ())
    probe.start()
    try:
        for check in CHECKS:
            if wanted and check.name not in wanted and check.name != "handshake":
                continue
            result = _run_one(check, ctx)
            report.checks.append(result)
            if on_result is not None:
                on_result(result)
        if ctx.info is not None:
            report.info = ctx.info.fields_dict()
            report.telemetry_rate_hz = ctx.telemetry_hz
            report.asked_telemetry_rate_hz = opts.telemetry_rate_hz
    finally:
        _leave(ctx)
        probe.close()
        host.close()
        report.host = host.summary()
    return report


def _leave(ctx: Context) -> None:
    """Leave the device as a host would: stopped, telemetry off, the default watchdog."""
    p = ctx.probe
    if p.link.failure is not None or ctx.info is None:
        return
    try:
        p.send(fp.Stop(servo_mask=fp.ALL_SERVOS))
        p.command(fp.ConfigureTelemetry, 0.2, rate_hz=0, servo_mask=fp.ALL_SERVOS, status_rate_hz=10)
        p.command(fp.ConfigureWatchdog, 0.2, timeout_ms=500)
        p.heartbeat(False)
    except LinkError:
        pass


def run_suite(
    device: str,
    options: SuiteOptions | None = None,
    *,
    only: Sequence[str] | None = None,
    on_result: Callable[[CheckResult], None] | None = None,
    on_progress: Callable[[str], None] | None = None,
) -> Report:
    """Open the device URI (serial: or can:) and run the suite on it. DeviceUriError for a URI that is
    not a link; LinkError when it cannot be opened."""
    unknown = sorted(set(only or ()) - set(check_names()))
    if unknown:
        raise ValueError(f"unknown check(s) {unknown}; the checks are: {', '.join(check_names())}")
    uri = parse_device_uri(device)
    if uri.kind not in ("serial", "can"):
        raise DeviceUriError(f"{device}: the conformance suite grades a firmware: give a serial: or can: URI")
    link = open_link(uri)
    return run_on_link(link, options, only=only, on_result=on_result, name=device, on_progress=on_progress)
