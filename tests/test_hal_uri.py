"""Device URIs parse as DESIGN.md says, and bad ones are refused naming what is wrong."""

from __future__ import annotations

import pytest

from hal.errors import DeviceUriError
from hal.uri import parse_device_uri


def test_sim() -> None:
    assert parse_device_uri("sim").kind == "sim"


@pytest.mark.parametrize(
    ("text", "port", "baud"),
    [
        ("serial:/dev/ttyUSB0", "/dev/ttyUSB0", 1_000_000),
        ("serial:COM3?baudrate=115200", "COM3", 115200),
        ("serial:socket://127.0.0.1:7000", "socket://127.0.0.1:7000", 1_000_000),
        ("serial:rfc2217://host:4000?baudrate=9600", "rfc2217://host:4000", 9600),
    ],
)
def test_serial(text: str, port: str, baud: int) -> None:
    uri = parse_device_uri(text)
    assert (uri.kind, uri.port, uri.baudrate) == ("serial", port, baud)


def test_can_with_extra_options_for_can_bus() -> None:
    uri = parse_device_uri("can:socketcand:vcan0?host=127.0.0.1&port=29536&node=3")
    assert (uri.kind, uri.interface, uri.channel, uri.node) == ("can", "socketcand", "vcan0", 3)
    assert uri.options == {"host": "127.0.0.1", "port": 29536}
    assert parse_device_uri("can:pcan:PCAN_USBBUS1?bitrate=1000000").options == {"bitrate": 1000000}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("usb:/dev/x", "unknown kind 'usb'"),
        ("serial:", "expected 'sim'"),
        ("serial:/dev/ttyUSB0?baud=9600", "unknown serial option"),
        ("serial:/dev/ttyUSB0?baudrate=fast", "baudrate must be a positive integer"),
        ("can:socketcan", "expected can:INTERFACE:CHANNEL"),
        ("can:virtual:x?node=16", "node must be 1..15"),
    ],
)
def test_bad_uris_name_the_problem(text: str, message: str) -> None:
    with pytest.raises(DeviceUriError, match=message):
        parse_device_uri(text)


def test_can_config_takes_everything_from_python_can_configuration(tmp_path: object) -> None:
    uri = parse_device_uri("can:config:bench?node=2")
    assert (uri.interface, uri.channel, uri.node, uri.options) == ("", "", 2, {"context": "bench"})


def test_python_can_config_file_is_honoured() -> None:
    import os
    from pathlib import Path

    from hal.firmware.links import CanLink

    rc = Path(os.environ["HOME"]) / ".canrc"
    rc.write_text("[default]\ninterface = virtual\nchannel = from-canrc\nreceive_own_messages = False\n")
    try:
        link = CanLink.open(parse_device_uri("can:config"))
        try:
            assert "from-canrc" in str(link.bus.channel_info)
        finally:
            link.close()
    finally:
        rc.unlink()
