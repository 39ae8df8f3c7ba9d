"""`crawler decode` and `crawler export` as a user runs them: real files, the command line's `main`
with the user's argv (in this process: tests/commands.py `in_process`, the exit code and output a
`python -m crawler` gives)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import can
import pytest

import firmware_protocol as fp
from hal.firmware.can_frames import to_can_message
from tests.commands import in_process

MESSAGES = [
    fp.Heartbeat(seq=1),
    fp.Telemetry(seq=2, servo=0, flags=1, position_mm=1.5, command_mm=1.25, current_a=0.25),
    fp.Start(seq=3, servo_mask=3, start_time_us=123456),
]


def crawler(*args: str) -> subprocess.CompletedProcess[str]:
    return in_process(*args)


def test_decode_serial_reports_messages_and_errors_with_offsets(tmp_path: Path) -> None:
    frames = [fp.encode_frame(m) for m in MESSAGES]
    garbage = b"\x05\x01\x02\x00"
    capture = frames[0] + garbage + frames[1] + frames[2]
    path = tmp_path / "capture.bin"
    path.write_bytes(capture)
    result = crawler("decode", "serial", str(path), "--json")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert [m["type"] for m in doc["messages"]] == ["Heartbeat", "Telemetry", "Start"]
    assert [m["offset"] for m in doc["messages"]] == [
        0,
        len(frames[0]) + 4,
        len(frames[0]) + 4 + len(frames[1]),
    ]
    assert doc["messages"][1]["fields"]["position_mm"] == 1.5
    assert doc["errors"] == [{"offset": len(frames[0]), "error": doc["errors"][0]["error"]}]
    text = crawler("decode", "serial", str(path))
    assert "Telemetry" in text.stdout and "ERROR" in text.stdout and "3 messages, 1 errors" in text.stdout


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_decode_can_logs_written_by_python_can(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"bus{suffix}"
    with can.Logger(str(path)) as logger:
        for i, msg in enumerate(MESSAGES):
            logger(to_can_message(fp.encode_can(msg, node=2), timestamp=1000.0 + i))
        logger(can.Message(arbitration_id=0x7F1, data=b"\x01", is_extended_id=False, timestamp=1003.0))
    result = crawler("decode", "can", str(path), "--json")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert [(m["offset"], m["type"], m["node"]) for m in doc["messages"]] == [
        (0, "Heartbeat", 2),
        (1, "Telemetry", 2),
        (2, "Start", 2),
    ]
    assert doc["messages"][2]["fields"]["start_time_us"] == 123456
    assert [e["offset"] for e in doc["errors"]] == [3]
    assert "0x7f" in doc["errors"][0]["error"]


def test_decode_missing_file_is_bad_input(tmp_path: Path) -> None:
    result = crawler("decode", "can", str(tmp_path / "nope.log"))
    assert result.returncode == 2
    assert "nope.log: no such file" in result.stderr and result.stdout == ""


def test_decode_unreadable_can_log_is_bad_input(tmp_path: Path) -> None:
    path = tmp_path / "weird.xyz"
    path.write_text("hello")
    result = crawler("decode", "can", str(path))
    assert result.returncode == 2 and "cannot read" in result.stderr


@pytest.mark.parametrize("what", ["dbc", "c-header", "vectors", "spec"])
def test_export_writes_each_artifact(tmp_path: Path, what: str) -> None:
    out = tmp_path / "artifact"
    result = crawler("export", what, "-o", str(out))
    assert result.returncode == 0, result.stderr
    text = out.read_text()
    assert f"{fp.SCHEMA_HASH:04X}" in text.upper() or str(fp.SCHEMA_HASH) in text
