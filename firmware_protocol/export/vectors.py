"""Test vectors: for every message, a few field values and the exact bytes every codec makes of them;
then what a device must answer to bad commands (`refusals`), the rounding rule's ties (`rounding`)
and serial frames a receiver must drop (`bad_frames`).

Kept in the repository as `firmware_protocol/vectors.json` so a firmware author can check an
implementation against it without Python; a test regenerates it and fails if they differ.
"""

from __future__ import annotations

import enum
import json
import random
from fractions import Fraction
from pathlib import Path
from typing import Any

from firmware_protocol import PROTOCOL_VERSION, SCHEMA_HASH
from firmware_protocol.can import encode_can
from firmware_protocol.messages import MESSAGES, EStop, Nack, Setpoint, refusal_for
from firmware_protocol.schema import MAX_PAYLOAD, Direction, FieldSpec, Message, to_raw
from firmware_protocol.serial import encode_frame, encode_raw_frame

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


def _pack_raw(cls: type[Message], raw: dict[str, int]) -> bytes:
    """`raw` packed as `cls`'s layout, unchecked (so a field may be out of its range)."""
    packed = 0
    for spec in cls.FIELDS:
        packed |= (raw[spec.name] & spec.mask) << spec.shift
    return packed.to_bytes(cls.SIZE, "little")


def _out_of_range(spec: FieldSpec) -> int | None:
    """A raw value the field's width holds but its range or enumeration does not, if any."""
    lo, hi = spec.raw_range
    if spec.enum is not None:
        members = {int(m) for m in spec.enum}
        if issubclass(spec.enum, enum.IntFlag):
            spare = ~sum(members) & spec.mask
            return spare & -spare or None  # the lowest bit it does not define
        return next((r for r in range(spec.mask + 1) if r not in members), None)
    if hi < spec.wire.raw_max:
        return hi + 1
    if lo > spec.wire.raw_min:
        return lo - 1
    return None


def _answer(message_id: int, payload: bytes) -> dict[str, Any] | str:
    if message_id == EStop.ID:
        return "estop"
    nack = refusal_for(message_id, payload)
    if nack is None:
        return "dropped"
    return {"message": "Nack", **nack.fields_dict()}


def refusal_vectors() -> list[dict[str, Any]]:
    """Intact frames a device must refuse (an acked command: its Nack), drop (an unacked message) or
    act on whatever their length (EStop)."""
    cases: list[tuple[str, int, bytes]] = []
    for cls in MESSAGES:
        if cls.DIRECTION is not Direction.HOST_TO_DEVICE:
            continue
        good = {s.name: _raw_choices(s)[0] for s in cls.FIELDS}
        if "seq" in good:
            good["seq"] = 0x5A  # echoed in the Nack
        payload = _pack_raw(cls, good)
        if cls.SIZE < MAX_PAYLOAD:  # (9 bytes fit neither a classic CAN frame nor a serial frame)
            cases.append((f"{cls.__name__}/long", cls.ID, payload + b"\x01"))
        if cls.SIZE:
            cases.append((f"{cls.__name__}/short", cls.ID, payload[:-1]))
        for spec in cls.FIELDS:
            bad = _out_of_range(spec)
            if bad is not None:
                cases.append(
                    (f"{cls.__name__}/{spec.name}", cls.ID, _pack_raw(cls, {**good, spec.name: bad}))
                )
    cases.append(("unknown id 0x7F", 0x7F, bytes([0x5A, 1, 2])))
    cases.append(("device → host id (Ack), serial only", Nack.ID - 1, bytes([0x25, 0x5A])))
    cases.append(("id byte 0xA5 (serial only)", 0xA5, bytes([0x5A])))
    return [
        {
            "name": name,
            "id": message_id,
            "payload_hex": payload.hex(),
            "serial_frame_hex": encode_raw_frame(message_id, payload).hex(),
            "answer": _answer(message_id, payload),
            # on CAN a device ignores device → host ids (other devices send them); ids are 7 bits
            "serial_only": "serial only" in name,
        }
        for name, message_id, payload in cases
    ]


def rounding_vectors() -> list[dict[str, Any]]:
    """For each scaled field, its two smallest ties (x × n = m + ½, with x exact in binary32 and
    binary64 alike), negated where the field is signed, and the raw value the rule makes of each."""
    out = []
    for cls in MESSAGES:
        for spec in cls.FIELDS:
            if spec.is_integer:
                continue
            n, ties = spec.per_unit, []
            for m in range(4 * n):
                x = Fraction(2 * m + 1, 2 * n)
                if x.denominator & (x.denominator - 1) == 0 and spec.lo <= x <= spec.hi:
                    ties.append(float(x))
                if len(ties) == 2:
                    break
            values = ties + ([-t for t in ties if spec.lo <= -t] if spec.wire.signed else [])
            for x in values:
                out.append(
                    {
                        "message": cls.__name__,
                        "field": spec.name,
                        "per_unit": n,
                        "value": x,
                        "raw": to_raw(x, n),
                    }
                )
    return out


def bad_frame_vectors() -> list[dict[str, Any]]:
    """Serial byte strings a receiver drops, and resynchronises after: `frames_bad` the frames a
    decoder counts as bad, `framing_errors` those of them that set the COMM bit (not intact: an intact
    frame of a wrong length is refused or dropped, and sets no COMM)."""
    setpoint = Setpoint(servo=0, seq=1, position_mm=1.0)
    good = encode_frame(setpoint)
    bad_crc = bytearray(good)
    bad_crc[-2] ^= 0x01 if bad_crc[-2] != 0x01 else 0x02  # a CRC byte changed, never to 0x00
    short = encode_raw_frame(Setpoint.ID, setpoint.encode()[:-1])
    cases = [
        ("bad CRC", bytes(bad_crc).hex(), 1, 1),
        ("bad COBS (a code byte past the end)", "0511223300", 1, 1),
        ("over-long (13 non-zero bytes)", "01" * 13 + "00", 1, 1),
        ("shorter than id + CRC", "03112200", 1, 1),
        ("empty frames are idle fill, not errors", "000000", 0, 0),
        ("garbage, then a good frame (resynchronised)", "7f7f7f00" + good.hex(), 1, 1),
        ("an intact Setpoint of 3 bytes (dropped: unacked; not a framing error)", short.hex(), 1, 0),
    ]
    out: list[dict[str, Any]] = [
        {"name": name, "bytes_hex": data, "frames_bad": bad, "framing_errors": framing}
        for name, data, bad, framing in cases
    ]
    out[5]["then"] = "Setpoint"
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
        "refusals": refusal_vectors(),
        "rounding": rounding_vectors(),
        "bad_frames": bad_frame_vectors(),
    }


def export_vectors() -> str:
    """The vectors file's text."""
    return json.dumps(vectors_document(), indent=1, ensure_ascii=False) + "\n"
