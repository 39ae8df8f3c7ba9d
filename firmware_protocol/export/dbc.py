"""The CAN mapping as a DBC file, for CAN tools (cantools, SavvyCAN, Vector CANdb++, …).

A DBC file names fixed arbitration ids, so it is written for one device node (default 1): messages
the host sends and the device's replies both use that node's ids.
"""

from __future__ import annotations

import enum

from firmware_protocol import PROTOCOL_VERSION, SCHEMA_HASH
from firmware_protocol.can import can_id
from firmware_protocol.messages import MESSAGES
from firmware_protocol.schema import Direction, FieldSpec

__all__ = ["export_dbc"]


def _signal(spec: FieldSpec, receiver: str) -> str:
    sign = "-" if spec.wire.signed else "+"
    scale = f"{spec.scale:.10g}"
    lo = spec.raw_range[0] * spec.scale
    hi = spec.raw_range[1] * spec.scale
    unit = spec.unit.replace('"', "'")
    return (
        f" SG_ {spec.name} : {spec.shift}|{spec.wire.bits}@1{sign} ({scale},0) "
        f'[{lo:.10g}|{hi:.10g}] "{unit}" {receiver}'
    )


def export_dbc(node: int = 1) -> str:
    """The DBC text for a device at CAN node `node`."""
    lines = [
        f'VERSION "crawler protocol v{PROTOCOL_VERSION} schema 0x{SCHEMA_HASH:04X}"',
        "",
        "NS_ :",
        "",
        "BS_:",
        "",
        "BU_: HOST DEVICE",
        "",
    ]
    comments, values = [], []
    for msg in MESSAGES:
        frame_id = can_id(msg.ID, node)
        sender, receiver = (
            ("HOST", "DEVICE") if msg.DIRECTION is Direction.HOST_TO_DEVICE else ("DEVICE", "HOST")
        )
        lines.append(f"BO_ {frame_id} {msg.__name__}: {msg.SIZE} {sender}")
        lines.extend(_signal(spec, receiver) for spec in msg.FIELDS)
        lines.append("")
        doc = (msg.__doc__ or "").strip().splitlines()[0].replace('"', "'")
        comments.append(f'CM_ BO_ {frame_id} "{doc}";')
        for spec in msg.FIELDS:
            comments.append(f'CM_ SG_ {frame_id} {spec.name} "{spec.doc.replace(chr(34), chr(39))}";')
            if spec.enum is not None and not issubclass(spec.enum, enum.IntFlag):
                pairs = " ".join(f'{int(m)} "{m.name}"' for m in spec.enum)
                values.append(f"VAL_ {frame_id} {spec.name} {pairs} ;")
    return "\n".join([*lines, *comments, "", *values, ""])
