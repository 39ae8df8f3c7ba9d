"""DYNAMIXEL X-series: the emulator judged by ROBOTIS's own client, the framing by an independent
CRC, and the backend end to end: info, monitor, the five Table 3 cases against the sim,
the servos' own watchdog when the host is killed, bad URIs refused before anything opens."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl

import pytest

from tests.emulator import emulator
from tests.servo_helpers import (
    run,
    run_json,
    trial_beside_the_sim,
)

sdk = pytest.importorskip("dynamixel_sdk")

FAST = "?baudrate=1000000"
BAD_URI = "dynamixel:/dev/null?ids=1"  # the servos at 1 Mbaud: a period's packets take 0.8 ms of wire time


def _rows(folder: Path) -> list[dict[str, Any]]:
    from trials.store import ResultsStore

    with ResultsStore.open(folder) as store:
        return store.rows()


def _port(uri: str) -> str:
    return uri.removeprefix("dynamixel:").partition("?")[0]


def test_the_official_sdk_pings_reads_and_moves_the_emulated_servos(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The SDK gives an answer 2 × LATENCY_TIMER + 2 ms (34 ms) to arrive, a USB adapter's latency; an
    # emulator in another process on a loaded test machine can take longer. 500 ms: the answers are
    # judged here, not their timing.
    monkeypatch.setattr(sdk.port_handler, "LATENCY_TIMER", 249)
    with emulator(tmp_path, "--dynamixel", FAST) as emu:
        assert emu.uri.startswith("dynamixel:/dev/pts/")
        port = sdk.PortHandler(_port(emu.uri))
        ph = sdk.PacketHandler(2.0)
        assert port.setBaudRate(1_000_000)
        try:
            for sid in (1, 2):
                model, result, error = ph.ping(port, sid)
                assert (result, error) == (sdk.COMM_SUCCESS, 0), ph.getTxRxResult(result)
                assert model == 1020  # XM430-W350
                number, result, _ = ph.read2ByteTxRx(port, sid, 0)  # Model Number, from the table
                assert result == sdk.COMM_SUCCESS and number == 1020
            _, result, _ = ph.ping(port, 3)
            assert result == sdk.COMM_RX_TIMEOUT  # nobody is id 3
            start, result, _ = ph.read4ByteTxRx(port, 1, 132)  # Present Position
            assert result == sdk.COMM_SUCCESS and start == 2048  # the slider at its centre
            # EEPROM is writable only with torque off, as on the servo
            assert ph.write1ByteTxRx(port, 1, 64, 1) == (sdk.COMM_SUCCESS, 0)
            _, error = ph.write1ByteTxRx(port, 1, 11, 1)  # Operating Mode, torque on
            assert error == 7  # Access Error
            assert ph.write4ByteTxRx(port, 1, 116, 2148) == (sdk.COMM_SUCCESS, 0)  # Goal Position
            goal, result, _ = ph.read4ByteTxRx(port, 1, 116)
            assert (goal, result) == (2148, sdk.COMM_SUCCESS)
            seen = []
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                pos, result, _ = ph.read4ByteTxRx(port, 1, 132)
                if result == sdk.COMM_SUCCESS:
                    seen.append(pos)
                    if abs(pos - 2148) <= 2:
                        break
                time.sleep(0.01)
            assert seen and abs(seen[-1] - 2148) <= 2, seen[-5:]
            assert any(2048 < p < 2146 for p in seen), "it moved there, not jumped"
            # Sync Write both goals in one packet, Fast Sync Read both back
            assert ph.write1ByteTxRx(port, 2, 64, 1) == (sdk.COMM_SUCCESS, 0)
            sw = sdk.GroupSyncWrite(port, ph, 116, 4)
            for sid, goal in ((1, 2000), (2, 2100)):
                sw.addParam(sid, list(goal.to_bytes(4, "little")))
            assert sw.txPacket() == sdk.COMM_SUCCESS
            time.sleep(0.5)
            sr = sdk.GroupSyncRead(port, ph, 126, 10)
            sr.addParam(1)
            sr.addParam(2)
            for read in (sr.fastSyncRead, sr.txRxPacket):
                assert read() == sdk.COMM_SUCCESS
                assert abs(sr.getData(1, 132, 4) - 2000) <= 2 and abs(sr.getData(2, 132, 4) - 2100) <= 2
        finally:
            port.closePort()


def test_the_crc_is_protocol_2s_by_an_independent_implementation() -> None:
    from crc import Calculator, Configuration

    from hal.dynamixel.table import crc16, stuff, unstuff

    # CRC-16/BUYPASS: polynomial 0x8005, initial 0, not reflected (the e-manual's "CRC" page)
    independent = Calculator(Configuration(16, 0x8005, 0, 0, False, False))
    ph = sdk.PacketHandler(2.0)
    rng = random.Random(3)
    for n in (1, 7, 64, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc16(data) == independent.checksum(data) == ph.updateCRC(0, list(data), n)
    # the e-manual's Read example: FF FF FD 00 01 07 00 02 84 00 04 00, CRC 1D 15
    assert crc16(bytes.fromhex("FFFFFD00010700028400040000")[:12]) == 0x151D
    assert stuff(b"\x55\x00\xff\xff\xfd\x01") == b"\x55\x00\xff\xff\xfd\xfd\x01"
    assert unstuff(stuff(b"\xff\xff\xfd\xff\xff\xfd")) == b"\xff\xff\xfd\xff\xff\xfd"


def test_info_and_monitor_on_the_emulated_servos(tmp_path: Path) -> None:
    with emulator(tmp_path, "--dynamixel", FAST + "&model=XL430-W250") as emu:
        doc = run_json("info", "--device", emu.uri)
        assert doc["info"]["firmware"].startswith("XL430-W250")
        assert "CURRENT_SENSE" not in doc["info"]["capabilities"]  # an XL430 reports load
        assert doc["device_limits"][0]["speed_mm_s"] == pytest.approx(265 * 0.229 / 60 * 250, rel=1e-3)
        proc = run("monitor", "--device", emu.uri, "--duration", "1", "--json")
        assert proc.returncode == 0, proc.stderr
        lines = [json.loads(line) for line in proc.stdout.splitlines()]
        assert lines and all(line["position_mm"] == [0.0, 0.0] for line in lines)
        assert all(line["samples"] > 0 for line in lines)
        # nothing was energized: info and monitor never turn the torque on
        assert not [e for e in emu.events() if e["event"] == "torque_on"]
        # an XL430 measures no current: a trial's current, energy and cost of transport are unknown
        # (null), not 0.0; its bus statistics stand where a firmware link's loss would
        proc = run(
            "trial", "--spine", "rigid", "--distance", "20", "--device", emu.uri,
            "--out", str(tmp_path / "t"), "--rerun", "off", "--json",
        )  # fmt: skip
        trial = json.loads(proc.stdout)
        assert trial["status"] == "completed", (trial["reason"], proc.stderr)
        assert trial["mean_current_a"] == [None, None] and trial["energy_j"] is None
        (row,) = _rows(tmp_path / "t")
        assert row["cost_of_transport"] is None and row["rms_current_rear_a"] is None
        assert trial["loss"]["bus"]["cycles"] > 0 and trial["loss"]["summary"].startswith("servo bus: ")


def test_a_trial_crawls_as_in_the_sim_at_the_commanded_phase(tmp_path: Path) -> None:
    """In real time at 100 goals a second, the paper's 7.54 N/mm: within 3 % of the sim (0.2-0.8 %
    measured). The five Table 3 cases, in the paper's order, are `python bench/servo_table3_bench.py`'s."""
    got = trial_beside_the_sim(tmp_path, ["--dynamixel", FAST], family="dynamixel")
    doc = got["doc"]
    assert doc["time_s"] == pytest.approx(got["sim_s"], rel=0.03), (doc["time_s"], got["sim_s"])
    assert abs(doc["measured_phase_deg"] - 180) < 5
    assert doc["loss"]["bus"]["failed_cycles"] == 0
    assert got["resets"] == [7.54]  # placed anew with the case's spring


def test_killing_the_host_stops_the_servos_by_their_own_watchdog(tmp_path: Path) -> None:
    with emulator(tmp_path, "--dynamixel", FAST) as emu:
        host = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "crawler",
                "drive",
                "--device",
                emu.uri + "&watchdog_ms=200",
                "--duration",
                "60",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            emu.wait_for("mark", 60)  # the run started
            time.sleep(1.0)
            killed_at = time.time()
            os.kill(host.pid, signal.SIGKILL)  # no stop, no torque off: only the servos can stop now
            host.wait(10)
            trips = [emu.wait_for("watchdog_trip", 10)]
        finally:
            if host.poll() is None:
                host.kill()
                host.wait()
        time.sleep(0.3)
        trips = [e for e in emu.events() if e["event"] == "watchdog_trip"]
    assert {e["id"] for e in trips} == {1, 2}
    for e in trips:
        # Bus Watchdog 10 × 20 ms: tripped after 200 ms of silence (checked every 2 ms of device time)
        assert 200 <= e["quiet_ms"] <= 215
        assert e["wall"] - killed_at < 1.0
    stopped = [e for e in emu.events() if e["event"] == "servos_stopped"]
    assert len(stopped) >= 2


@pytest.mark.parametrize(
    ("uri", "says"),
    [
        ("dynamixel:/dev/null?ids=1", "two different ids"),
        ("dynamixel:/dev/null?ids=1,2&baudrate=12345", "baudrate must be one"),
        ("dynamixel:/dev/null?speeed=2", "unknown option"),
        ("dynamixel:/dev/null?mm_per_rev=-3", "mm_per_rev must be positive"),
        ("dynamixel:/dev/null?watchdog_ms=5", "watchdog_ms must be 20..2540"),
    ],
)
def test_bad_uris_are_refused_before_anything_opens(uri: str, says: str) -> None:
    from hal.errors import DeviceUriError
    from hal.uri import parse_device_uri

    with pytest.raises(DeviceUriError, match=says):
        parse_device_uri(uri)


def test_the_command_line_says_so_in_one_line_and_exits_2() -> None:
    proc = run("info", "--device", BAD_URI)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and BAD_URI in proc.stderr


def test_a_missing_servo_is_named(tmp_path: Path) -> None:
    with emulator(tmp_path, "--dynamixel", FAST) as emu:
        proc = run("info", "--device", emu.uri.replace("ids=1,2", "ids=1,7"))
    assert proc.returncode == 1
    assert "no servo answers as id 7" in proc.stderr


def test_the_printed_uri_says_the_mapping_and_the_plant_channel(tmp_path: Path) -> None:
    with emulator(tmp_path, "--dynamixel", "?ids=3,4&mm_per_rev=200&dir=1,-1") as emu:
        _, _, query = emu.uri.partition("?")
        opts = dict(parse_qsl(query))
        assert opts["ids"] == "3,4" and opts["baudrate"] == "57600"  # the servos' factory baud rate
        assert opts["mm_per_rev"] == "200" and opts["dir"] == "1,-1"
        assert opts["plant"].startswith("127.0.0.1:")
