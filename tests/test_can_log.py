"""The raw CAN traffic a link logs, read back with python-can's own readers: every frame sent and
received, while a link's reader thread and its sender write to the log at once."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import pytest

import firmware_protocol as fp
from hal.firmware.can_frames import from_can_message, read_can_log, to_can_message
from hal.firmware.links import CanLink

N = 6000  # frames each way: enough that an unguarded writer interleaves (it lost ~95 % at 30k)


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_a_can_link_logs_every_frame_it_sends_and_receives_at_once(tmp_path: Path, suffix: str) -> None:
    # no digits in the name: python-can takes them for a channel number (see the test below)
    letters = str.maketrans("0123456789", "ghijklmnop")
    channel = f"crawler-log-{suffix[1:]}-{id(tmp_path):x}".translate(letters)
    host_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    device_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    path = tmp_path / f"bus{suffix}"
    link = CanLink(host_bus, node=1, log_path=path)
    link.start()

    def device() -> None:
        for i in range(N):
            msg = fp.Telemetry(
                seq=i & 0xFF, servo=i & 1, flags=0, position_mm=1.0, command_mm=1.0, current_a=0.1
            )
            device_bus.send(to_can_message(fp.encode_can(msg, node=1), timestamp=time.time()))

    sender = threading.Thread(target=device)
    sender.start()
    for i in range(N):
        link.send(fp.Heartbeat(seq=i & 0xFF))
    sender.join()
    deadline = time.monotonic() + 30.0
    while link.frames_received < N and time.monotonic() < deadline:
        time.sleep(0.01)
    link.close()
    device_bus.shutdown()
    assert link.frames_received == N

    frames = list(read_can_log(path))  # raises where the file is broken
    by_type = {"Telemetry": 0, "Heartbeat": 0}
    for raw in frames:
        _, msg = fp.decode_can(from_can_message(raw))
        by_type[type(msg).__name__] += 1
    assert by_type == {"Telemetry": N, "Heartbeat": N}


def test_a_log_that_cannot_be_written_warns_and_the_link_goes_on(tmp_path: Path) -> None:
    """A BLF file holds a channel number below 65536; python-can reads one from a channel's name
    ("bench99999" is channel 99999). The log stops with a warning naming it; the link still hears
    its device (before, the reader thread died of the struct error and the link went silent)."""
    host_bus = can.Bus(interface="virtual", channel="bench99999", receive_own_messages=False)
    device_bus = can.Bus(interface="virtual", channel="bench99999", receive_own_messages=False)
    path = tmp_path / "bus.blf"
    link = CanLink(host_bus, node=1, log_path=path)
    link.start()
    with pytest.warns(RuntimeWarning, match=r"bus\.blf: the CAN log stopped here \(error"):
        for i in range(50):
            status = fp.Status(
                seq=i,
                state=fp.DeviceState(0),
                faults=fp.FaultFlags(0),
                bus_voltage_v=12.0,
                schema_hash=fp.SCHEMA_HASH,
                heartbeat_seq=0,
            )
            device_bus.send(to_can_message(fp.encode_can(status, node=1)))
        deadline = time.monotonic() + 10.0
        while link.frames_received < 50 and time.monotonic() < deadline:
            time.sleep(0.01)
    link.send(fp.Heartbeat(seq=1))
    link.close()
    device_bus.shutdown()
    assert link.frames_received == 50 and link.failure is None
    assert list(read_can_log(path)) == []  # closed cleanly: a file its reader opens
