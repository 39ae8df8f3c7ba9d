"""Feetech STS3215: the emulator judged by Feetech's own client (feetech-servo-sdk), `info` and what it
says of the missing watchdog, the servos answering through a slow plant reset, a missing servo
named, bad URIs refused before anything opens. The real-time ones are in test_feetech_device.py."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from tests.emulator import emulator
from tests.servo_helpers import run

sdk = pytest.importorskip("scservo_sdk")


def _port(uri: str) -> str:
    return uri.removeprefix("feetech:").partition("?")[0]


def _sdk_port(uri: str, monkeypatch: pytest.MonkeyPatch) -> Any:
    # The SDK waits 2 × LATENCY_TIMER + 2 ms (34 ms) for an answer, a USB adapter's latency; an emulator
    # in another process on a loaded test machine can take longer. The answers are judged here.
    monkeypatch.setattr(sdk.port_handler, "LATENCY_TIMER", 249)
    port = sdk.PortHandler(_port(uri))
    assert port.setBaudRate(1_000_000)
    return port


def test_the_official_sdk_pings_reads_and_moves_the_emulated_servos(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with emulator(tmp_path, "--kind", "feetech") as emu:
        assert emu.uri.startswith("feetech:/dev/pts/") and "baudrate=1000000" in emu.uri
        port = _sdk_port(emu.uri, monkeypatch)
        ph = sdk.PacketHandler(0)
        try:
            for sid in (1, 2):
                model, result, error = ph.ping(port, sid)  # a Ping, then a Read of Model Number (3)
                assert (result, error) == (sdk.COMM_SUCCESS, 0), ph.getTxRxResult(result)
                assert model == 777  # STS3215
            _, result, _ = ph.ping(port, 3)
            assert result == sdk.COMM_RX_TIMEOUT  # nobody is id 3
            start, result, _ = ph.read2ByteTxRx(port, 1, 56)  # Present Position
            assert result == sdk.COMM_SUCCESS and start == 2048  # the slider at its centre
            limit, result, _ = ph.read2ByteTxRx(port, 1, 28)  # Protection Current, 6.5 mA units
            assert (limit, result) == (500, sdk.COMM_SUCCESS)
            assert ph.write1ByteTxRx(port, 1, 40, 1) == (sdk.COMM_SUCCESS, 0)  # Torque Enable
            assert ph.write2ByteTxRx(port, 1, 46, 400) == (sdk.COMM_SUCCESS, 0)  # Goal Speed, steps/s
            assert ph.write2ByteTxRx(port, 1, 42, 2148) == (sdk.COMM_SUCCESS, 0)  # Goal Position
            goal, result, _ = ph.read2ByteTxRx(port, 1, 42)
            assert (goal, result) == (2148, sdk.COMM_SUCCESS)
            seen = []
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                pos, result, _ = ph.read2ByteTxRx(port, 1, 56)
                if result == sdk.COMM_SUCCESS:
                    seen.append(pos)
                    if abs(pos - 2148) <= 2:
                        break
                time.sleep(0.01)
            assert seen and abs(seen[-1] - 2148) <= 2, seen[-5:]
            assert any(2060 < p < 2140 for p in seen), "it moved there at 400 steps/s, not jumped"
            # Sync Write both goals in one packet (Feetech's SyncWritePosEx layout), Sync Read both back
            assert ph.write1ByteTxRx(port, 2, 40, 1) == (sdk.COMM_SUCCESS, 0)
            sw = sdk.GroupSyncWrite(port, ph, 41, 7)
            for sid, goal in ((1, 2000), (2, 2100)):
                sw.addParam(sid, [0, goal & 0xFF, goal >> 8, 0, 0, 0, 0])  # speed 0: flat out
            assert sw.txPacket() == sdk.COMM_SUCCESS
            time.sleep(0.5)
            sr = sdk.GroupSyncRead(port, ph, 56, 15)
            sr.addParam(1)
            sr.addParam(2)
            assert sr.txRxPacket() == sdk.COMM_SUCCESS
            assert abs(sr.getData(1, 56, 2) - 2000) <= 2 and abs(sr.getData(2, 56, 2) - 2100) <= 2
            assert sr.getData(1, 62, 1) == 74  # Present Voltage, 0.1 V
        finally:
            port.closePort()


def test_info_says_the_servos_have_no_watchdog_and_names_a_missing_one(tmp_path: Path) -> None:
    with emulator(tmp_path, "--kind", "feetech") as emu:
        proc = run("info", "--device", emu.uri, "--json")
        assert proc.returncode == 0, proc.stderr
        doc = json.loads(proc.stdout)
        assert doc["info"]["firmware"] == "STS3215 fw 3.6"
        assert "CURRENT_SENSE" in doc["info"]["capabilities"]
        assert doc["servo_watchdog"]["present"] is False and doc["servo_watchdog"]["period_ms"] is None
        assert "stay powered" in doc["servo_watchdog"]["meaning"]
        assert "no watchdog of their own" in proc.stderr and "emergency stop" in proc.stderr
        assert doc["device_limits"][0]["current_a"] == pytest.approx(3.25)
        assert doc["device_limits"][0]["speed_mm_s"] == pytest.approx(52 / 60 * 250, rel=1e-3)
        text = run("info", "--device", emu.uri)
        assert "servo watchdog: none (these servos have no watchdog" in text.stdout
        # nothing was energized: info never turns the torque on
        assert not [e for e in emu.events() if e["event"] == "torque_on"]
        missing = run("info", "--device", emu.uri.replace("ids=1,2", "ids=1,7"))
        assert missing.returncode == 1 and "no servo answers as id 7" in missing.stderr


def test_the_servos_answer_throughout_a_slow_plant_reset(monkeypatch: pytest.MonkeyPatch) -> None:
    """A plant that takes 0.4 s to make (a heavier model, a plugin's own) is made on a thread of the
    emulator's own: every read the SDK makes meanwhile is answered within its default timeout."""
    from crawler.wiring import stiffness_plant_factory
    from hal.feetech.emulator import FeetechEmulator
    from hal.servo.plant_channel import PlantChannelClient
    from sim import SimParams

    quick = stiffness_plant_factory(SimParams())
    slow_ones: list[float | None] = []

    def slow(stiffness: float | None) -> Any:
        if slow_ones or stiffness is not None:  # the emulator's own first plant is quick
            slow_ones.append(stiffness)
            time.sleep(0.4)
        return quick(stiffness)

    emu = FeetechEmulator("", slow)
    emu.start()
    client = PlantChannelClient(emu.channel.describe())
    port = sdk.PortHandler(emu.port.slave_name)  # the SDK's own timeouts, unpatched (34 ms)
    try:
        assert port.setBaudRate(1_000_000)
        ph = sdk.PacketHandler(0)
        done = threading.Event()
        resetter = threading.Thread(target=lambda: (client.reset(3, 7.54), done.set()))
        resetter.start()
        answered, gaps, last = 0, [], time.monotonic()
        while not done.is_set():
            _, result, _ = ph.read2ByteTxRx(port, 1, 56)
            if result == sdk.COMM_SUCCESS:
                now = time.monotonic()
                answered, gaps, last = answered + 1, [*gaps, now - last], now
        resetter.join()
        # the servos went on answering while the plant was made (0.4 s); a read lost to a busy host
        # (the SDK waits 34 ms) is a gap of tens of ms, not the plant's 400
        assert slow_ones == [7.54] and answered > 20 and max(gaps) < 0.2, (answered, max(gaps))
    finally:
        port.closePort()
        client.close()
        emu.stop()
        emu.close()


@pytest.mark.parametrize(
    ("uri", "says"),
    [
        ("feetech:/dev/null?ids=1", "two different ids"),
        ("feetech:/dev/null?ids=1,2&baudrate=76800", "the SDK cannot open it"),
        ("feetech:/dev/null?speeed=2", "unknown option"),
        ("feetech:/dev/null?mm_per_rev=-3", "mm_per_rev must be positive"),
        ("feetech:?ids=1,2", "expected feetech:PORT"),
    ],
)
def test_bad_uris_are_refused_before_anything_opens(uri: str, says: str) -> None:
    from hal.errors import DeviceUriError
    from hal.uri import parse_device_uri

    with pytest.raises(DeviceUriError, match=says):
        parse_device_uri(uri)
