"""Mutation testing of the modules that compute what users see and what the robot obeys.

    python bench/mutation.py                    # every module below, its fast tests
    python bench/mutation.py stats phase        # some of them
    python bench/mutation.py session --tests tests/test_hal_session.py   # other tests
    python bench/mutation.py --list             # the modules and their tests

For each module this copies the working tree to a scratch folder, configures mutmut there
(`[tool.mutmut]`: the module's files to mutate, its tests to select from) and runs
`mutmut run --max-children N`. mutmut plants one small change at a time (an operator, a number,
a comparison, a keyword argument dropped…) and runs only the tests that called the changed
function; a mutant is *killed* when a test fails (or times out), *survived* when none does.

The score per module is killed / (mutants − judged equivalent). Equivalent mutants (a change no
test could see because the behaviour is the same) are listed with the reason for each in
`bench/mutation_equivalent.toml`; a listed mutant that no longer survives is reported as stale.
String-literal mutations (`"text"` → `"XXtextXX"`) are left out by default: the text of messages
is checked by substring, which such a mutant always keeps. `--strings` puts them back.

The tests selected are the in-process ones (mutmut sees calls only in its own process, so a
test that runs the device in another process kills nothing here even when it would catch the
bug): the figures are a lower bound on what the whole suite catches. Not run in CI: slow.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["crawler", "firmware_protocol", "hal", "sim", "trials"]


@dataclass(frozen=True)
class Module:
    files: tuple[str, ...]  # what is mutated (globs relative to the root)
    tests: tuple[str, ...]  # where mutmut selects the tests that cover each function


# The modules of issue 14 and the fast, in-process tests that guard them.
MODULES: dict[str, Module] = {
    "protocol": Module(
        ("firmware_protocol/*.py",),
        (
            "tests/test_protocol_messages.py",
            "tests/test_protocol_roundtrip.py",
            "tests/test_serial_framing.py",
            "tests/test_waveform.py",
            "tests/test_protocol_exports.py",
            "tests/test_known_protocol.py",
        ),
    ),
    # session, virtual_firmware: their known-answer files only. tests/test_hal_session.py runs the
    # firmware at speed with a streaming host (12 s, and its direct-mode phase check fails on a
    # loaded machine, which makes mutmut's clean run fail and check nothing); its guards are
    # repeated here as exact tests. `--tests tests/test_hal_session.py` still measures it.
    "session": Module(("hal/firmware/session.py",), ("tests/test_known_session.py",)),
    "virtual_firmware": Module(
        ("hal/firmware/virtual_firmware.py",), ("tests/test_known_virtual_firmware.py",)
    ),
    "stats": Module(("trials/stats.py",), ("tests/test_known_stats.py",)),
    "phase": Module(("trials/phase_fit.py", "trials/phase.py"), ("tests/test_known_phase.py",)),
    "trial": Module(("trials/trial.py",), ("tests/test_known_trial.py",)),
    "store": Module(("trials/store.py",), ("tests/test_store.py", "tests/test_known_store.py")),
    # Not tests/test_hal_session.py: two of its tests time the device clock and fail on a loaded
    # machine, and then mutmut cannot run at all; test_known_limits drives the same virtual firmware
    # on a pty without timing assertions.
    # compare: its known answers are worked out from a sim campaign's rows, edited in the store
    # (tests/test_compare_sim.py; tests/test_compare.py puts the virtual firmware beside it, in
    # another process, and would kill nothing here).
    "compare": Module(("trials/compare.py",), ("tests/test_compare_sim.py",)),
    "limits": Module(
        ("hal/robot.py", "hal/sim_robot.py", "hal/firmware/robot.py", "crawler/wiring.py"),
        ("tests/test_known_limits.py",),
    ),
}

STRING_MUTATIONS = ["string.wrap", "string.upper", "string.lower", "string.method.swap"]
KILLED = {"killed", "timeout"}


def tracked_files(root: Path) -> list[str]:
    """The working tree as git sees it: committed and new files, not ignored ones."""
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=root,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return [f for f in out.splitlines() if (root / f).is_file() and not f.startswith(("runs/", "firmware/"))]


def prepare(
    name: str, module: Module, tests: tuple[str, ...], work: Path, strings: bool, timeout_multiplier: float
) -> None:
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    for rel in tracked_files(ROOT):
        dest = work / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dest)
    missing = [t for t in tests if not (work / t).exists()]
    tests = tuple(t for t in tests if t not in missing)
    if missing:
        print(f"{name}: no such test file yet: {', '.join(missing)}", file=sys.stderr)
    if not tests:
        raise SystemExit(f"{name}: no tests to select from")
    # mutmut runs the tests in its own forked processes and traces calls in them: no xdist workers.
    text = re.sub(r"^addopts = .*$", 'addopts = "-ra"', (work / "pyproject.toml").read_text(), flags=re.M)
    config = {
        "source_paths": PACKAGES,
        "only_mutate": list(module.files),
        "also_copy": ["docs", "README.md", "bench"],
        "pytest_add_cli_args_test_selection": list(tests),
        "pytest_add_cli_args": ["-p", "no:cacheprovider", "-q", "-x"],
        "disable_mutation_types": [] if strings else STRING_MUTATIONS,
        # A mutant that hangs (a wait without its timeout) is stopped after this many times its
        # tests' own duration (mutmut's default, 15×, waits minutes on each one of the device tests).
        "timeout_multiplier": timeout_multiplier,
    }
    lines = ["", "[tool.mutmut]"] + [f"{k} = {json.dumps(v)}" for k, v in config.items()]
    (work / "pyproject.toml").write_text(text + "\n".join(lines) + "\n")


def results(work: Path) -> dict[str, str]:
    """Mutant name → mutmut's status, from `mutmut results --all true`."""
    out = subprocess.run(
        [sys.executable, "-m", "mutmut", "results", "--all", "true"],
        cwd=work,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    status = {}
    for line in out.splitlines():
        key, sep, value = line.strip().partition(": ")
        if sep:
            status[key] = value.strip()
    return status


def show(work: Path, mutant: str) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "mutmut", "show", mutant], cwd=work, capture_output=True, text=True
    ).stdout
    return "\n".join(line for line in out.splitlines() if line[:1] in "+-" and line[:3] not in ("---", "+++"))


def equivalents() -> dict[str, str]:
    path = ROOT / "bench" / "mutation_equivalent.toml"
    if not path.exists():
        return {}
    data = tomllib.loads(path.read_text())
    return {k: str(v) for k, v in data.get("equivalent", {}).items()}


def run_module(name: str, args: argparse.Namespace) -> dict[str, object]:
    module = MODULES[name]
    tests = tuple(args.tests) if args.tests else module.tests
    work = Path(args.workdir) / name
    prepare(name, module, tests, work, args.strings, args.timeout_multiplier)
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    t0 = time.monotonic()
    run = [sys.executable, "-m", "mutmut", "run", "--max-children", str(args.jobs)]
    quiet = subprocess.DEVNULL if not args.verbose else None
    chosen: list[str] | None = None
    if args.sample:
        # mutmut makes every mutant on its first run; running just the first of each function's
        # makes them all, and then a random sample of them is run.
        subprocess.run([*run, "*__mutmut_1"], cwd=work, env=env, stdout=quiet, check=False)
        every = sorted(results(work))
        chosen = sorted(random.Random(args.seed).sample(every, min(args.sample, len(every))))
        subprocess.run([*run, *chosen], cwd=work, env=env, stdout=quiet, check=False)
    else:
        subprocess.run(run, cwd=work, env=env, stdout=quiet, check=False)
    took = time.monotonic() - t0
    status = results(work)
    if chosen is not None:
        status = {k: status[k] for k in chosen}
    judged = equivalents()
    counts: dict[str, int] = {}
    for s in status.values():
        counts[s] = counts.get(s, 0) + 1
    killed = sum(1 for s in status.values() if s in KILLED)
    survivors = sorted(k for k, s in status.items() if s not in KILLED)
    equivalent = [k for k in survivors if k in judged]
    stale = sorted(k for k in judged if k.startswith(_prefixes(module)) and k not in survivors)
    live = [k for k in survivors if k not in judged]
    scored = len(status) - len(equivalent)
    score = killed / scored if scored else float("nan")
    return {
        "module": name,
        "files": list(module.files),
        "tests": list(tests),
        "mutants": len(status),
        "status": counts,
        "killed": killed,
        "equivalent": len(equivalent),
        "score": round(score, 4),
        "seconds": round(took, 1),
        "survivors": {k: show(work, k) for k in live} if args.show else live,
        "stale_equivalents": stale,
    }


def _prefixes(module: Module) -> tuple[str, ...]:
    return tuple(f.replace("/*.py", ".").replace(".py", ".").replace("/", ".") for f in module.files)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("modules", nargs="*", metavar="MODULE", help=", ".join(MODULES) + " (default: all)")
    ap.add_argument("--tests", nargs="+", metavar="FILE", help="select from these test files instead")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 2, help="mutants run at once")
    ap.add_argument("--workdir", default=f"/tmp/crawler-mutation-{ROOT.name}", help="scratch folder")
    ap.add_argument("--strings", action="store_true", help="also mutate string literals")
    ap.add_argument(
        "--timeout-multiplier",
        type=float,
        default=4.0,
        metavar="X",
        help="a mutant whose tests run X times longer than unmutated counts as a timeout (killed)",
    )
    ap.add_argument("--show", action="store_true", help="print each survivor's diff")
    ap.add_argument("--sample", type=int, metavar="N", help="run only N mutants drawn at random")
    ap.add_argument("--seed", type=int, default=14, help="of the --sample draw")
    ap.add_argument("--json", metavar="FILE", help="also write the figures here")
    ap.add_argument("--list", action="store_true", help="list the modules and their tests")
    ap.add_argument("-v", "--verbose", action="store_true", help="mutmut's own progress")
    args = ap.parse_args()
    if args.list:
        for name, m in MODULES.items():
            print(f"{name:18} {' '.join(m.files)}\n{'':18} tests: {' '.join(m.tests)}")
        return
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown:
        ap.error(f"no such module: {', '.join(unknown)} (choose from {', '.join(MODULES)})")
    figures = []
    for name in args.modules or list(MODULES):
        r = run_module(name, args)
        figures.append(r)
        print(
            f"{name:18} {r['killed']:4d} killed of {r['mutants']:4d}, {r['equivalent']:3d} equivalent: "
            f"score {100 * float(r['score']):5.1f} %  ({r['seconds']} s)  {r['status']}",
            flush=True,
        )
        survivors = r["survivors"]
        for k in survivors:
            print(f"    survived {k}")
            if isinstance(survivors, dict) and survivors[k]:
                print("      " + survivors[k].replace("\n", "\n      "))
        for k in r["stale_equivalents"]:  # type: ignore[union-attr]
            print(f"    listed as equivalent but not a survivor now: {k}")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
