"""`crawler decode`: read a captured serial byte stream or a CAN log and list what it carries."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from firmware_protocol import BadFrame, RemoteProtocolError, SerialDecoder, decode_can
from hal.firmware.can_frames import from_can_message, read_can_log

__all__ = ["decode_can_log", "decode_serial_capture", "format_report"]

CHUNK = 1 << 16


def decode_serial_capture(path: Path) -> dict[str, Any]:
    """Messages and errors in a raw serial capture; offsets are byte offsets in the file."""
    decoder = SerialDecoder(max_errors_kept=0)
    messages: list[dict[str, Any]] = []
    errors: list[dict[str, Any]] = []
    with path.open("rb") as f:
        while chunk := f.read(CHUNK):
            decoder.feed(chunk)
            for item in decoder.events():
                if isinstance(item, BadFrame):
                    errors.append({"offset": item.offset, "error": str(item.error)})
                else:
                    msg = item.message
                    messages.append(
                        {"offset": item.offset, "type": type(msg).__name__, "fields": msg.fields_dict()}
                    )
    return {"messages": messages, "errors": errors}


def decode_can_log(path: Path) -> dict[str, Any]:
    """Messages and errors in a CAN log (.log, .asc, .blf, …); offsets are frame indices."""
    messages: list[dict[str, Any]] = []
    errors: list[dict[str, Any]] = []
    try:
        frames = list(read_can_log(path))
    except Exception as exc:  # python-can's readers raise their own errors, struct's and zlib's
        raise ValueError(f"not a CAN log python-can can read ({type(exc).__name__}: {exc})") from exc
    for index, raw in enumerate(frames):
        if raw.is_error_frame or raw.is_remote_frame:
            kind = "error frame" if raw.is_error_frame else "remote frame"
            errors.append({"offset": index, "error": f"{kind} (id {raw.arbitration_id:#x})"})
            continue
        try:
            node, msg = decode_can(from_can_message(raw))
        except RemoteProtocolError as exc:
            errors.append({"offset": index, "error": str(exc)})
            continue
        messages.append(
            {
                "offset": index,
                "type": type(msg).__name__,
                "fields": msg.fields_dict(),
                "node": node,
                "timestamp": raw.timestamp,
            }
        )
    return {"messages": messages, "errors": errors}


def format_report(report: dict[str, Any]) -> str:
    """The report as text, one line per message or error, in stream order."""
    rows = [(m["offset"], 0, m) for m in report["messages"]] + [(e["offset"], 1, e) for e in report["errors"]]
    lines = []
    for offset, kind, item in sorted(rows, key=lambda r: (r[0], r[1])):
        if kind:
            lines.append(f"{offset:>8}  ERROR  {item['error']}")
        else:
            fields = " ".join(f"{k}={v}" for k, v in item["fields"].items())
            lines.append(f"{offset:>8}  {item['type']:<18} {fields}")
    lines.append(f"{len(report['messages'])} messages, {len(report['errors'])} errors")
    return "\n".join(lines)
