"""Test vectors: for every message, a few field values and the exact bytes every codec makes of them.

Kept in the repository as `firmware_protocol/vectors.json` so a firmware author can check an
implementation against it without Python; a test regenerates it and fails if they differ.
"""

from __future__ import annotations

import enum
import json
import random
from pathlib import Path
from typing import Any

from firmware_protocol import PROTOCOL_VERSION, SCHEMA_HASH
from firmware_protocol.can import encode_can
from firmware_protocol.messages import MESSAGES
from firmware_protocol.schema import FieldSpec, Message
from firmware_protocol.serial import encode_frame

__all__ = ["VECTORS_PATH", "VECTOR_NODE", "export_vectors", "vector_messages"]

VECTORS_PATH = Path(__file__).resolve().parent.parent / "vectors.json"
VECTOR_NODE = 1


def _raw_choices(spec: FieldSpec) -> list[int]:
    """Raw values a field may take (its enumeration, else its range ends)."""
    if spec.enum is None:
        return list(spec.raw_range)
    members = [int(m) for m in spec.enum]
    if issubclass(spec.enum, enum.IntFlag):
        return [0, sum(members)]
    return [min(members), max(members)]


def _raw_random(spec: FieldSpec, rng: random.Random) -> int:
    if spec.enum is None:
        return rng.randint(*spec.raw_range)
    members = [int(m) for m in spec.enum]
    if issubclass(spec.enum, enum.IntFlag):
        return sum(m for m in members if rng.random() < 0.5)
    return rng.choice(members)


def vector_messages() -> list[tuple[str, Message, dict[str, int]]]:
    """(name, message, raw field values) for each vector: every message at its minimum, maximum and
    one seeded random point."""
    out = []
    for cls in MESSAGES:
        rng = random.Random(cls.ID)
        cases = {
            "min": {s.name: _raw_choices(s)[0] for s in cls.FIELDS},
            "max": {s.name: _raw_choices(s)[1] for s in cls.FIELDS},
            "mid": {s.name: _raw_random(s, rng) for s in cls.FIELDS},
        }
        seen: set[tuple[int, ...]] = set()
        for label, raw in cases.items():
            key = tuple(raw.values())
            if key in seen:
                continue
            seen.add(key)
            out.append((f"{cls.__name__}/{label}", cls.from_raw(**raw), raw))
    return out


def vectors_document() -> dict[str, Any]:
    vectors = []
    for name, msg, raw in vector_messages():
        frame = encode_can(msg, VECTOR_NODE)
        vectors.append(
            {
                "name": name,
                "message": type(msg).__name__,
                "id": msg.ID,
                "fields": msg.fields_dict(),
                "raw": raw,
                "payload_hex": msg.encode().hex(),
                "can_id": frame.arbitration_id,
                "can_data_hex": frame.data.hex(),
                "serial_frame_hex": encode_frame(msg).hex(),
            }
        )
    return {
        "protocol_version": PROTOCOL_VERSION,
        "schema_hash": SCHEMA_HASH,
        "can_node": VECTOR_NODE,
        "vectors": vectors,
    }


def export_vectors() -> str:
    """The vectors file's text."""
    return json.dumps(vectors_document(), indent=1, ensure_ascii=False) + "\n"
