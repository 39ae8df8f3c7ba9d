"""The C reference firmware (firmware/): its checked-in header, its strict build, and the host
driving it for real — the POSIX build on a pty and the Cortex-M3 image on QEMU's mps2-an385 — with
`crawler` in another process, as a user would. The QEMU tests skip, naming the Debian packages,
where the cross compiler or the emulator is missing."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.c_firmware import FIRMWARE, RUN, firmware

ROOT = Path(__file__).resolve().parent.parent
STRICT = "-std=c99 -Wall -Wextra -pedantic -Werror"
HAVE_ARM = shutil.which("arm-none-eabi-gcc") is not None
HAVE_QEMU = shutil.which("qemu-system-arm") is not None
needs_arm = pytest.mark.skipif(
    not HAVE_ARM,
    reason="arm-none-eabi-gcc not installed "
    "(Debian: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi)",
)
needs_qemu = pytest.mark.skipif(
    not (HAVE_ARM and HAVE_QEMU),
    reason="qemu-system-arm or arm-none-eabi-gcc not installed (Debian: apt-get install qemu-system-arm "
    "gcc-arm-none-eabi libnewlib-arm-none-eabi)",
)
FLASH_BUDGET = 32 * 1024
RAM_BUDGET = 8 * 1024


def crawler(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crawler", *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module", autouse=True)
def built() -> None:
    """Build once (firmware/run would build on first use; doing it here keeps timings honest)."""
    subprocess.run(["make", "-s", "-C", str(FIRMWARE)], check=True, capture_output=True, timeout=300)


COURSE_MM = 150  # in real time: about 2 s of crawling after the 1 s soft start


def trial(uri: str, out: Path, *extra: str) -> dict[str, Any]:
    result = crawler(
        "trial",
        "--spine",
        "rigid",
        "--distance",
        str(COURSE_MM),
        "--device",
        uri,
        "--yes",
        "--json",
        "--rerun",
        "off",
        "--out",
        str(out),
        *extra,
    )
    assert result.returncode == 0, result.stderr
    doc: dict[str, Any] = json.loads(result.stdout)
    return doc


def info(uri: str) -> subprocess.CompletedProcess[str]:
    return crawler("info", "--device", uri, "--json", timeout=60)


# ---------------------------------------------------------------------------------- build


def test_checked_in_header_is_what_crawler_exports(tmp_path: Path) -> None:
    out = tmp_path / "crawler_protocol.h"
    result = crawler("export", "c-header", "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert (FIRMWARE / "include" / "crawler_protocol.h").read_text() == out.read_text(), (
        "firmware/include/crawler_protocol.h is stale: run "
        "`crawler export c-header -o firmware/include/crawler_protocol.h`"
    )


@pytest.fixture(scope="module")
def strict_build(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """`make -C firmware BUILD=DIR` from scratch: the build folder and make's output."""
    out = tmp_path_factory.mktemp("build")
    result = subprocess.run(
        ["make", "-C", str(FIRMWARE), f"BUILD={out}"], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return out, result.stdout


def test_make_builds_every_port_it_has_a_compiler_for_with_strict_flags(
    strict_build: tuple[Path, str],
) -> None:
    out, log = strict_build
    compiler = re.compile(r"^(cc|gcc|clang|arm-none-eabi-gcc) ")
    commands = [line for line in log.splitlines() if compiler.match(line)]
    assert len(commands) == (2 if HAVE_ARM else 1), commands
    assert all(STRICT in c for c in commands), commands
    binary = out / "posix" / "crawler-fw-posix"
    help_text = subprocess.run([str(binary), "--help"], capture_output=True, text=True, timeout=10).stdout
    for fault in ("corrupt=N", "no-ack=ID", "watchdog-late", "drop-telemetry=N"):
        assert fault in help_text
    assert (out / "mps2-an385" / "crawler-fw.elf").exists() == HAVE_ARM


@needs_arm
def test_the_mcu_image_fits_its_budget(strict_build: tuple[Path, str]) -> None:
    elf = strict_build[0] / "mps2-an385" / "crawler-fw.elf"
    sizes = subprocess.run(["arm-none-eabi-size", "-A", str(elf)], capture_output=True, text=True, check=True)
    section = {m[1]: int(m[2]) for m in re.finditer(r"^(\.\w[\w.]*)\s+(\d+)", sizes.stdout, re.M)}
    flash = section[".text"] + section.get(".ARM.exidx", 0) + section.get(".data", 0)
    ram = section.get(".data", 0) + section[".bss"] + section[".stack"]
    assert flash <= FLASH_BUDGET, f"flash {flash} B"
    assert ram <= RAM_BUDGET, f"RAM {ram} B"


def test_bad_usage_is_one_line_and_exit_2() -> None:
    for args in (["posix", "--fault", "bogus"], ["posix", "--tcp", "99999"], ["nonsense"]):
        result = subprocess.run([str(RUN), *args], capture_output=True, text=True, timeout=60)
        assert result.returncode == 2, (args, result.stderr)
        assert result.stdout == ""
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr


# ---------------------------------------------------------------------------------- on the POSIX build


def test_trials_on_the_posix_firmware_by_odometry_and_by_finish_line(tmp_path: Path) -> None:
    # The device clock starts 3 s before its 32-bit wrap: the wrap falls in the handshake's time
    # syncs or in the crawl itself.
    with firmware("posix", "--clock-start", str((1 << 32) - 3_000_000)) as uri:
        assert re.fullmatch(r"serial:/dev/pts/\d+", uri)
        by_odometry = trial(uri, tmp_path / "a")
    assert by_odometry["status"] == "completed", by_odometry["reason"]
    assert by_odometry["distance_mm"] == pytest.approx(COURSE_MM)
    assert abs(by_odometry["measured_phase_deg"] - 180.0) < 1.0
    # the stand-in's odometry: about 4·A·f, after the soft start
    assert 0.5 * 4 * 11.0 * 2.18 < by_odometry["mean_speed_mm_s"] < 1.2 * 4 * 11.0 * 2.18
    # a robot without odometry, with a finish-line sensor at the finish: the same crossing, timed by it
    with firmware("posix", "--no-odometry", "--finish-line", str(COURSE_MM)) as uri:
        by_sensor = trial(uri, tmp_path / "b")
    assert by_sensor["status"] == "completed", by_sensor["reason"]
    assert by_sensor["time_s"] == pytest.approx(by_odometry["time_s"], abs=0.02)


def test_info_over_tcp_reports_the_firmwares_own_maxima() -> None:
    # 12.345 mm cannot be carried (0.01 mm): reported rounded toward zero, and accepted back (v2 sent
    # 12.35 and refused the host's ConfigureLimits of it, so no session could open)
    with firmware("posix", "--tcp", "0", "--max-current", "3", "--max-travel", "12.345") as uri:
        assert re.fullmatch(r"serial:socket://127\.0\.0\.1:\d+", uri)
        result = info(uri)
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert doc["info"]["protocol_version"] == 3
    # its DeviceTiming: the 1 ms control period, and the host's 500 Hz telemetry fits it
    assert doc["control_period_us"] == 1000 and doc["telemetry_rate_hz"] == 500
    assert [lim["current_a"] for lim in doc["device_limits"]] == [3.0, 3.0]
    assert [lim["travel_mm"] for lim in doc["device_limits"]] == [12.34, 12.34]
    assert [lim["current_a"] for lim in doc["limits"]] == [3.0, 3.0]  # the lower of asked and allowed
    assert set(doc["info"]["capabilities"]) >= {"OSCILLATOR", "DIRECT_SETPOINT", "ODOMETRY"}
    # the C firmware's clock is the host's monotonic clock: 1 lies in the range the round trips
    # allow (a fit's standard error said 1.0018 ± 0.0004 here: too narrow by five times)
    clock = doc["clock"]
    lo, hi = clock["drift_range"]
    assert clock["exchanges"] >= 7 and lo <= 1 <= hi and hi - lo < 0.05, clock


@pytest.mark.parametrize(
    ("fault", "check"),
    [
        ("corrupt=20", lambda doc: doc["loss"]["bad_frames"] > 0),
        ("drop-telemetry=25", lambda doc: sum(doc["loss"]["telemetry_lost"]) > 0),
    ],
)
def test_device_side_faults_show_on_the_host(fault: str, check: Any) -> None:
    with firmware("posix", "--fault", fault) as uri:
        result = info(uri)
    doc = json.loads(result.stdout)
    assert check(doc), doc["loss"]


def test_a_command_never_answered_fails_naming_it() -> None:
    with firmware("posix", "--fault", "no-ack=0x24") as uri:
        result = info(uri)
    assert result.returncode != 0
    assert "ConfigureWatchdog" in result.stdout + result.stderr


# ---------------------------------------------------------------------------------- on the MCU image


@needs_qemu
def test_trial_on_the_qemu_cortex_m3_image_completes_at_the_commanded_phase(tmp_path: Path) -> None:
    with firmware("qemu") as uri:
        assert re.fullmatch(r"serial:socket://127\.0\.0\.1:\d+", uri)
        doc = trial(uri, tmp_path / "runs")
    assert doc["status"] == "completed", doc["reason"]
    assert doc["distance_mm"] == pytest.approx(COURSE_MM)
    assert abs(doc["measured_phase_deg"] - 180.0) < 1.0
