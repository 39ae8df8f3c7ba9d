"""Protocol v2: what an independent firmware author found wrong in v1, pinned.

The enumeration tables, Fault.value units, the watchdog across host sessions, device limits the
host discovers, `info` telling what the device had latched when it connected, and how fast the host
leaves after losing the link.
"""

from __future__ import annotations

import enum
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial as pyserial
from cobs import cobs

import firmware_protocol as fp
from firmware_protocol.export.spec import export_spec
from firmware_protocol.messages import MEANINGS
from tests.emulator import emulator

ENUMS: list[type[enum.Enum]] = sorted(
    {f.enum for m in fp.MESSAGES for f in m.FIELDS if f.enum is not None}, key=lambda e: e.__name__
)


def _crawler(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crawler", *args], capture_output=True, text=True, timeout=timeout
    )


def test_every_enumeration_member_has_its_own_meaning() -> None:
    seen: dict[str, str] = {}
    for kind in ENUMS:
        assert kind in MEANINGS, f"{kind.__name__} has no table of meanings"
        for member in kind:
            text = MEANINGS[kind].get(member, "")
            assert text.strip(), f"{kind.__name__}.{member.name} has no documented meaning"
            assert text not in seen, f"{kind.__name__}.{member.name} repeats {seen.get(text)}'s meaning"
            seen[text] = f"{kind.__name__}.{member.name}"


def test_the_spec_tables_show_each_members_own_meaning() -> None:
    spec = export_spec()
    for kind in ENUMS:
        section = spec.split(f"### {kind.__name__}", 1)[1].split("\n### ", 1)[0]
        for member in kind:
            row = re.search(rf"^\| [^|]+ \| {member.name} \| (.*) \|$", section, re.M)
            assert row is not None, f"{kind.__name__}.{member.name} missing from the spec"
            assert row.group(1) == fp.meaning(member), f"{kind.__name__}.{member.name}"


def test_fault_values_are_given_in_their_units() -> None:
    assert fp.describe_fault(fp.FaultCode.OVERCURRENT, 0, 10_000) == "over-current on servo 0: 10.0 A"
    assert fp.describe_fault(fp.FaultCode.WATCHDOG, 0xFF, 312) == "watchdog on the device: 312 ms"
    assert fp.describe_fault(fp.FaultCode.UNDERVOLTAGE, 0xFF, 5320) == "undervoltage on the device: 5.32 V"
    assert fp.describe_fault(fp.FaultCode.TRAVEL_LIMIT, 1, -1234) == "travel limit on servo 1: -12.34 mm"
    for code in fp.FaultCode:  # every code's unit is stated in the spec
        assert "value:" in fp.meaning(code)


def test_odometry_range_is_printed_at_its_resolution() -> None:
    spec = export_spec()
    assert "-838860.8 … 838860.7" in spec
    assert "838860.7000000001" not in spec and "838861" not in spec


@pytest.mark.anywhere  # a watchdog trip and what info reads of it afterwards: no timing judged
def test_info_after_a_killed_drive_reports_the_watchdog_fault_it_found(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial", "--speed", "2") as emu:
        drive = subprocess.Popen(
            [sys.executable, "-m", "crawler", "drive", "--device", emu.uri, "--duration", "600"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        emu.wait_for("start")
        drive.kill()  # SIGKILL: no soft stop, no e-stop; the device's watchdog must act
        drive.wait()
        emu.wait_for("watchdog_trip")
        first = _crawler("info", "--device", emu.uri, "--json")
        assert first.returncode == 0, first.stderr
        doc = json.loads(first.stdout)
        assert "WATCHDOG" in doc["faults_at_connect"]
        assert doc["state_at_connect"] == "FAULT"
        assert doc["state"] == "IDLE" and doc["faults"] == []  # cleared by this session, after reading
        # the same after a drive killed again, seen through monitor: what it cleared is shown first
        drive = subprocess.Popen(
            [sys.executable, "-m", "crawler", "drive", "--device", emu.uri, "--duration", "600"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        emu.wait_for("start", nth=2)
        drive.kill()
        drive.wait()
        emu.wait_for("watchdog_trip", nth=2)
        seen = _crawler("monitor", "--device", emu.uri, "--duration", "0.5")
        assert seen.returncode == 0, seen.stderr
        head, *readings = seen.stdout.splitlines()
        assert head == "at connect: FAULT faults=WATCHDOG (latched; cleared on connect)", seen.stdout
        assert readings and all(line.startswith("IDLE     faults=none") for line in readings), readings
        # a second session in a row finds nothing latched: the device sat IDLE, watchdog disarmed
        time.sleep(1.5)  # several watchdog timeouts with no host at all
        second = _crawler("info", "--device", emu.uri, "--json")
        assert second.returncode == 0, second.stderr
        assert json.loads(second.stdout)["faults_at_connect"] == []
    trips = [e for e in emu.events() if e["event"] == "watchdog_trip"]
    assert len(trips) == 2, trips


@pytest.mark.anywhere  # limits and refusals
def test_device_maxima_below_the_hosts_defaults(tmp_path: Path) -> None:
    # A firmware that allows 10 mm, 3 A and 300 mm/s where the host would ask 15 mm, 5 A, 400 mm/s.
    with emulator(tmp_path, "--serial", "--speed", "5", "--maxima", "10,3,300") as emu:
        info = _crawler("info", "--device", emu.uri, "--json")
        assert info.returncode == 0, info.stderr
        doc = json.loads(info.stdout)
        assert doc["device_limits"][0] == {"travel_mm": 10.0, "current_a": 3.0, "speed_mm_s": 300.0}
        assert doc["limits"][0] == {"travel_mm": 10.0, "current_a": 3.0, "speed_mm_s": 300.0}
        # the user may ask for less than the device allows, never more
        asked = _crawler("info", "--device", emu.uri, "--json", "--set", "limits.current_a=2")
        lower = json.loads(asked.stdout)
        assert lower["limits"][1]["current_a"] == 2.0
        # a drive that needs 11 mm of travel is refused before anything moves, naming the device's limit
        refused = _crawler("drive", "--device", emu.uri, "--amplitude", "11", "--duration", "1")
        assert refused.returncode == 2, refused.stderr
        assert "travel limit of 10 mm (the device's maximum)" in refused.stderr
    assert not [e for e in emu.events() if e["event"] == "start"]


def test_bad_limit_settings_are_usage_errors() -> None:
    bad = _crawler("info", "--set", "limits.current_a=-1")
    assert bad.returncode == 2 and "limits.current_a=-1" in bad.stderr
    typo = _crawler("info", "--set", "limits.curent_a=1")
    assert typo.returncode == 2 and "unknown limit" in typo.stderr


def test_the_host_leaves_within_2_s_of_losing_the_link(tmp_path: Path) -> None:
    # The link goes quiet 1 s of device time after the Start; the host detects it after 1 s
    # without Status (LinkLost), e-stops, and must exit within 2 s of that.
    with emulator(tmp_path, "--serial", "--faults", "stall=30@1") as emu:
        host = subprocess.Popen(
            [sys.executable, "-m", "crawler", "drive", "--device", emu.uri, "--duration", "60"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        stall = emu.wait_for("stall_begin")
        _, err = host.communicate(timeout=30)
        left_s = time.time() - stall["wall"]
    assert host.returncode == 1, err
    assert "LinkLost" in err and "e-stop" in err
    assert left_s < 1.0 + 2.0 + 1.0, f"the host took {left_s:.1f} s after the link went quiet"  # v1: 6–7 s


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--tcp", "127.0.0.1:99999"], "0–65535"),
        (["--serial", "--events", "/nonexistent-dir/e.jsonl"], "--events"),
        (["--serial", "--maxima", "10,x,3"], "--maxima"),
    ],
)
def test_emulate_refuses_bad_input_with_exit_2(args: list[str], message: str) -> None:
    got = _crawler("emulate", *args, timeout=20)
    assert got.returncode == 2, got.stderr
    assert message in got.stderr and "Traceback" not in got.stderr


def test_emulate_never_replaces_a_users_file(tmp_path: Path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    got = _crawler("emulate", "--serial", str(notes), timeout=20)
    assert got.returncode == 2, got.stderr
    assert notes.read_text() == "my notes\n"


def test_drive_refuses_a_phase_that_is_not_a_number() -> None:
    got = _crawler("drive", "--phase", "nan")
    assert got.returncode == 2 and "--phase nan" in got.stderr


def _frames_until(port: object, want: type[fp.Message], timeout_s: float = 3.0) -> list[fp.Message]:
    assert isinstance(port, pyserial.SerialBase)
    dec = fp.SerialDecoder()
    got: list[fp.Message] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not any(isinstance(m, want) for m in got):
        dec.feed(port.read(4096))
        got += list(dec.messages())
    return got


def test_unknown_ids_and_bad_commands_are_answered_as_the_spec_says(tmp_path: Path) -> None:
    with emulator(tmp_path, "--serial") as emu:
        port = pyserial.serial_for_url(emu.uri.removeprefix("serial:"), timeout=0.05)
        try:
            cases = [
                # (message id, payload, the Nack the spec asks for)
                (0x55, bytes([7, 1, 2]), (fp.NackCode.UNKNOWN_COMMAND, 7, 0)),  # no such id
                (fp.Status.ID, bytes(8), (fp.NackCode.UNKNOWN_COMMAND, 0, 0)),  # a device → host id
                (fp.ConfigureWatchdog.ID, bytes([9, 1]), (fp.NackCode.BAD_VALUE, 9, 0xFF)),  # short
                (fp.ConfigureWatchdog.ID, bytes([3, 1, 0]), (fp.NackCode.BAD_VALUE, 3, 1)),  # 1 ms < 10
            ]
            for message_id, payload, (error, seq, detail) in cases:
                body = bytes([message_id]) + payload
                crc = fp.crc16(body).to_bytes(2, "little")
                frame = cobs.encode(body + crc) + b"\0"
                port.write(frame)
                nacks = [m for m in _frames_until(port, fp.Nack) if isinstance(m, fp.Nack)]
                assert nacks, f"no Nack for id {message_id:#x}"
                n = nacks[0]
                assert (n.command_id, n.seq, n.error, n.detail) == (message_id, seq, error, detail)
        finally:
            port.close()


@pytest.mark.parametrize(
    ("faults", "codes"),
    [
        ("die=1", (1,)),
        ("stall=20@1", (1,)),
        ("overcurrent=1", (1,)),
        ("reset=1", (1,)),
        ("drop=0.05,seed=3", (0, 1)),  # a lossy link may complete (saying so) or end the trial
    ],
)
def test_every_fault_path_gives_one_json_document(
    tmp_path: Path, faults: str, codes: tuple[int, ...]
) -> None:
    with emulator(tmp_path, "--serial", "--speed", "10", "--faults", faults) as emu:
        got = _crawler(
            "trial", "--spine", "rigid", "--distance", "600", "--device", emu.uri,
            "--out", str(tmp_path / "run"), "--rerun", "off", "--json",
        )  # fmt: skip
    assert got.returncode in codes, got.stderr
    lines = [line for line in got.stdout.splitlines() if line.strip()]
    assert len(lines) == 1, got.stdout  # exactly one document, whatever happened
    doc = json.loads(lines[0])
    assert doc["status"] in ("completed", "fault", "timeout", "aborted", "error"), doc
    if got.returncode:  # why: an error that ended the command, or the faulted trial's own reason
        assert ("error" in doc and doc["error"]["message"]) or (doc["status"] == "fault" and doc["reason"]), (
            doc
        )
        assert doc["out"] == str(tmp_path / "run")
