"""`crawler conformance --device URI`: grade a firmware against the protocol, check by check.

Each check prints its measured figure beside its limit and the spec section it enforces (with
`--json`, one document: `{"passed", "verdict", "device", "info", "host", "checks": [{"name",
"passed", "measured", "limit", "section", "unit", "skipped", "detail", "duration_s",
"inconclusive", "host_stall"}, …]}`). The verdict is "conforms", "does not conform", or
"inconclusive" when the only failures are timing checks the host itself was too busy to time (it
measures its own timers and a loopback round trip throughout; `host`). Exit 0 when every check
passed (skipped ones do not fail), 1 when one failed, the verdict is inconclusive, or the device
could not be reached, 2 on bad usage. docs/conformance.md lists the checks. `--list` prints every
rule of the spec with the checks that judge it, or why none does (`hal.conformance.rules`).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from crawler.common import EXIT_FAILED, EXIT_OK, DeviceError, UsageError
from crawler.common import emit as _emit

__all__ = ["add_parser", "cmd_conformance"]

QUICK_SOAK_S = 2.0


def add_parser(sub: Any, common_parent: argparse.ArgumentParser) -> None:
    """Register the `conformance` subcommand (`sub` is build_parser's subparsers object)."""
    p = sub.add_parser(
        "conformance",
        parents=[common_parent],
        help="grade a firmware against the protocol, check by check",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument(
        "--device",
        metavar="URI",
        help="serial:PORT[?baudrate=N] | can:INTERFACE:CHANNEL[?bitrate=N&node=N] (required but with --list)",
    )
    p.add_argument(
        "--list",
        action="store_true",
        help="print every rule of the spec with the checks that judge it, or why none does; grade nothing",
    )
    p.add_argument(
        "--quick", action="store_true", help=f"a {QUICK_SOAK_S:g} s telemetry soak, not 10 s (for tests)"
    )
    p.add_argument("--soak", type=float, metavar="S", help="seconds of the telemetry soak (default 10)")
    p.add_argument("--only", metavar="NAME[,NAME…]", help="run only these checks (the handshake always runs)")
    p.add_argument(
        "--host-allowance",
        type=float,
        default=5.0,
        metavar="MS",
        help="what the host adds to every round trip, added to the spec's 10 ms (default 5)",
    )
    p.set_defaults(run=cmd_conformance)


def _list_rules(args: argparse.Namespace) -> int:
    from hal.conformance.rules import NO_CHECK_YET, RULES

    doc = {
        "status": "ok",
        "rules": [r.as_dict() for r in RULES],
        "checked": sum(1 for r in RULES if r.checks),
        "no_check_yet": sum(1 for r in RULES if r.why_not.startswith(NO_CHECK_YET)),
    }

    def text(d: dict[str, Any]) -> str:
        lines = []
        for r in d["rules"]:
            judged = ", ".join(r["checks"]) if r["checks"] else f"— {r['why_not']}"
            lines.append(f"{r['name']:<30} {judged}\n    {r['rule']}  [{r['section']}]")
        untestable = len(d["rules"]) - d["checked"] - d["no_check_yet"]
        lines.append(
            f"{len(d['rules'])} rules: {d['checked']} judged by a check, {d['no_check_yet']} with no check "
            f"yet, {untestable} not testable through the protocol"
        )
        return "\n".join(lines)

    _emit(args, doc, text)
    return EXIT_OK


def _format(result: Any) -> str:
    mark = "SKIP" if result.skipped else "PASS" if result.passed else "FAIL"
    if result.inconclusive:
        mark = "BUSY"  # failed by no more than the host itself lost
    unit = f" {result.unit}" if result.unit else ""
    measured = "" if result.measured is None else f"{result.measured}{unit}"
    line = f"{mark}  {result.name:<24} {measured:<34} limit: {result.limit or '—'}  [{result.section}]"
    if result.detail and (not result.passed or result.skipped):
        line += f"\n      {result.detail}"
    return line


def _summary(doc: dict[str, Any]) -> str:
    checks = doc["checks"]
    failed = [c["name"] for c in checks if not c["passed"] and not c["inconclusive"]]
    busy = [c["name"] for c in checks if c["inconclusive"]]
    skipped = sum(1 for c in checks if c["skipped"])
    ran = len(checks) - skipped
    passed = ran - len(failed) - len(busy)
    if doc["verdict"] == "conforms":
        verdict = "CONFORMS"
    elif doc["verdict"] == "inconclusive":
        verdict = f"INCONCLUSIVE (the host was too busy to time: {', '.join(busy)}; rerun on a quiet host)"
    else:
        verdict = f"DOES NOT CONFORM (failed: {', '.join(failed)})"
        if busy:
            verdict += f"; the host was too busy to time {', '.join(busy)}"
    host = doc.get("host") or {}
    line = f"{doc['device']}: {passed}/{ran} checks passed, {skipped} skipped — {verdict}"
    if host.get("samples"):
        line += (
            f"\nhost: timers late {host['timer_late_p99_ms']} ms (p99), {host['timer_late_max_ms']} ms "
            f"(worst); loopback round trip {host['loopback_rtt_p99_ms']} ms (p99), "
            f"{host['loopback_rtt_max_ms']} ms (worst); {host['stalled_ms']} ms in stalls of 20 ms or more"
        )
    elif host.get("error"):
        line += f"\nhost: {host['error']}"
    rate, asked = doc.get("telemetry_rate_hz"), doc.get("asked_telemetry_rate_hz")
    if rate and asked and rate < asked:
        line += (
            f"\ntelemetry at {rate} Hz: the device refused {asked} Hz as not dividing its control rate "
            "(a control period of more than 1 ms, which the spec allows)"
        )
    return line


def cmd_conformance(args: argparse.Namespace) -> int:
    from hal.conformance import SuiteOptions, check_names, run_suite
    from hal.errors import DeviceUriError, LinkError

    if args.list:
        return _list_rules(args)
    if not args.device:
        raise UsageError("--device URI is required (or --list, for the rules and their checks)")
    only = [n.strip() for n in (args.only or "").split(",") if n.strip()]
    unknown = sorted(set(only) - set(check_names()))
    if unknown:
        raise UsageError(
            f"--only {','.join(unknown)}: no such check; the checks are {', '.join(check_names())}"
        )
    soak_s = args.soak if args.soak is not None else (QUICK_SOAK_S if args.quick else 10.0)
    if not 0.5 <= soak_s <= 600:
        raise UsageError(f"--soak {soak_s:g}: expected 0.5 to 600 seconds")
    if not 0 <= args.host_allowance <= 100:
        raise UsageError(f"--host-allowance {args.host_allowance:g}: expected 0 to 100 ms")
    options = SuiteOptions(soak_s=soak_s, host_allowance_s=args.host_allowance / 1000)

    def progress(result: Any) -> None:
        if not args.json:
            print(_format(result), flush=True)

    def waiting(text: str) -> None:
        if not args.json:
            print(f"      … {text}", flush=True)

    try:
        report = run_suite(args.device, options, only=only or None, on_result=progress, on_progress=waiting)
    except DeviceUriError as exc:
        raise UsageError(str(exc)) from exc
    except LinkError as exc:
        raise DeviceError(str(exc)) from exc
    doc = report.as_dict()
    if args.json:
        _emit(args, doc, _summary)
        if not report.passed:  # the document is for scripts; one line on stderr for the reader
            print(f"crawler: conformance: {_summary(doc).splitlines()[0]}", file=sys.stderr)
    else:
        print(_summary(doc))
    sys.stdout.flush()
    return EXIT_OK if report.passed else EXIT_FAILED
