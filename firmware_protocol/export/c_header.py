"""A C99 header for firmware: ids, sizes, scales, ranges, structs, pack/unpack/check functions, the
CRC, COBS framing and the schema hash — everything generated from the same definitions as the Python
codec, so the two cannot drift. Structs hold raw wire values: physical = raw / n, where each scaled
field's `…_PER_UNIT` is that whole n (100 for 0.01 mm; no float scale is given). A scaled field's
member is named `<quantity>_raw` (`position_raw`, in 0.01 mm), never by its physical unit, and comes
with inline helpers `crawler_<message>_<field>_from_raw()` (raw / n) and `…_to_raw()` (the spec's
rounding rule: nearest, ties away from zero, on the exact product; clamped to range).
`crawler_<message>_check()` names the first invalid field of a payload, as `Nack BAD_VALUE` must.
"""

from __future__ import annotations

import enum
import re

from firmware_protocol import MAX_FRAME, PROTOCOL_VERSION, SCHEMA_HASH
from firmware_protocol.messages import MESSAGES, EStop
from firmware_protocol.schema import FieldSpec, Message, WireType

__all__ = ["c_field", "c_name", "c_type", "export_c_header"]

PREFIX = "crawler"


def c_name(msg: type[Message]) -> str:
    """snake_case of a message class name: `StageWaveform` → `stage_waveform`."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", msg.__name__).lower()


_UNIT_SUFFIX = re.compile(r"_(n_per_mm|mm_s|per_s|mm|deg|hz|a|v)$")


def c_field(spec: FieldSpec) -> str:
    """The struct member of a field: its own name when raw is physical (scale 1), else `<quantity>_raw`
    (`position_mm` → `position_raw`), so a reader cannot take a raw count for millimetres."""
    return spec.name if spec.is_integer else _UNIT_SUFFIX.sub("", spec.name) + "_raw"


def c_type(wire: WireType) -> str:
    for bits in (8, 16, 32):
        if wire.bits <= bits:
            return f"{'int' if wire.signed else 'uint'}{bits}_t"
    raise ValueError(f"no C type for {wire.name}")


def _define(name: str, value: str, comment: str = "") -> str:
    line = f"#define {name} {value}"
    return f"{line:<64} /* {comment} */" if comment else line


def _per_unit(spec: FieldSpec) -> str:
    return f"1/{spec.per_unit}" if not spec.is_integer else "1"


def _field_checks(msg: type[Message], failed: str) -> list[str]:
    """The lines that read each field of `v` and `return <failed>` (formatted with the field's index)
    if its raw value is out of range or not in its enumeration."""
    up = c_name(msg).upper()
    out = []
    for i, s in enumerate(msg.FIELDS):
        mask = (1 << s.wire.bits) - 1
        raw = f"(int64_t)((v >> {s.shift}) & 0x{mask:X}u)"
        if s.wire.signed:
            raw = f"crawler_sign_extend({raw}, {s.wire.bits})"
        f = f"CRAWLER_{up}_{s.name.upper()}"
        bad = failed.format(index=i)
        out.append("    {")
        out.append(f"        int64_t r = {raw};")
        out.append(f"        if (r < {f}_RAW_MIN || r > {f}_RAW_MAX) return {bad};")
        if s.enum is not None and issubclass(s.enum, enum.IntFlag):
            allowed = sum(int(x) for x in s.enum)
            out.append(f"        if (r & ~0x{allowed:X}LL) return {bad};")
        elif s.enum is not None:
            cond = " && ".join(f"r != {int(x)}" for x in s.enum)
            out.append(f"        if ({cond}) return {bad};")
        if failed == "CRAWLER_ERR_VALUE":
            out.append(f"        m->{c_field(s)} = ({c_type(s.wire)})r;")
        out.append("    }")
    return out


def _int_literal(value: int) -> str:
    return f"({value + 1}LL - 1)" if value < -(2**31) + 1 else (f"{value}" if value >= 0 else f"({value})")


def _message_block(msg: type[Message]) -> list[str]:
    n = c_name(msg)
    up = n.upper()
    doc = (msg.__doc__ or "").strip().splitlines()[0]
    out = [
        f"/* ---- {msg.__name__} (0x{msg.ID:02X}, {msg.DIRECTION.value}{', acked' if msg.ACKED else ''}): "
        f"{doc} */",
        _define(f"CRAWLER_ID_{up}", f"0x{msg.ID:02X}u"),
        _define(f"CRAWLER_SIZE_{up}", f"{msg.SIZE}u"),
    ]
    for s in msg.FIELDS:
        f = f"CRAWLER_{up}_{s.name.upper()}"
        unit = f" {s.unit}" if s.unit else ""
        out.append(
            _define(
                f"{f}_PER_UNIT", f"{s.per_unit}", f"{s.wire.name} at bit {s.shift}; raw / per unit ={unit}"
            )
        )
        out.append(_define(f"{f}_RAW_MIN", _int_literal(s.raw_range[0])))
        out.append(_define(f"{f}_RAW_MAX", _int_literal(s.raw_range[1])))
    out.append("typedef struct {")
    if not msg.FIELDS:
        out.append("    uint8_t unused_; /* no fields: C99 has no empty structs */")
    for s in msg.FIELDS:
        unit = f"raw, / {s.per_unit} = {s.unit or 'physical'}; " if not s.is_integer else ""
        out.append(f"    {c_type(s.wire)} {c_field(s)}; /* {unit}{s.doc} */")
    out.append(f"}} {PREFIX}_{n}_t;")
    out.append("")
    # pack
    out.append(f"static inline void {PREFIX}_{n}_pack(const {PREFIX}_{n}_t *m, uint8_t *out)")
    out.append("{")
    out.append("    uint64_t v = 0;")
    for s in msg.FIELDS:
        mask = (1 << s.wire.bits) - 1
        out.append(f"    v |= ((uint64_t)(int64_t)m->{c_field(s)} & 0x{mask:X}u) << {s.shift};")
    if not msg.FIELDS:
        out.append("    (void)m;")
    out.append(f"    crawler_put_le(v, out, {msg.SIZE}u);")
    out.append("}")
    out.append("")
    if msg is EStop:  # the spec's one exception: any intact frame of its id is an EStop
        return [*out, *_estop_unpack_and_check(n)]
    # unpack
    out.append(f"/* 0 on success; CRAWLER_ERR_LENGTH or CRAWLER_ERR_VALUE if not a valid {msg.__name__}. */")
    out.append(f"static inline int {PREFIX}_{n}_unpack({PREFIX}_{n}_t *m, const uint8_t *in, size_t len)")
    out.append("{")
    out.append("    uint64_t v;")
    out.append(f"    if (len != {msg.SIZE}u) return CRAWLER_ERR_LENGTH;")
    out.append(f"    v = crawler_get_le(in, {msg.SIZE}u);")
    if not msg.FIELDS:
        out.append("    (void)v;")
        out.append("    m->unused_ = 0;")
    out += _field_checks(msg, "CRAWLER_ERR_VALUE")
    out.append("    return 0;")
    out.append("}")
    out.append("")
    # check: the Nack BAD_VALUE detail
    out.append(
        f"/* CRAWLER_CHECK_OK if this is a valid {msg.__name__} payload; CRAWLER_CHECK_LENGTH if its length "
        "is wrong; else the index of its first invalid field (Nack BAD_VALUE's detail). */"
    )
    out.append(f"static inline int {PREFIX}_{n}_check(const uint8_t *in, size_t len)")
    out.append("{")
    out.append("    uint64_t v;")
    out.append(f"    if (len != {msg.SIZE}u) return CRAWLER_CHECK_LENGTH;")
    out.append(f"    v = crawler_get_le(in, {msg.SIZE}u);")
    if not msg.FIELDS:
        out.append("    (void)v;")
    out += _field_checks(msg, "{index}")
    out.append("    return CRAWLER_CHECK_OK;")
    out.append("}")
    out.append("")
    for s in msg.FIELDS:
        if s.is_integer:
            continue
        f = f"CRAWLER_{up}_{s.name.upper()}"
        fn = f"{PREFIX}_{n}_{s.name}"
        unit = s.unit or "physical units"
        out += [
            f"/* {msg.__name__}.{s.name}: raw → {unit} (raw / {s.per_unit}, correctly rounded). */",
            f"static inline float {fn}_from_raw(int32_t raw) {{ return (float)raw / (float){f}_PER_UNIT; }}",
            f"/* {msg.__name__}.{s.name}: {unit} → raw by the spec's rounding rule, clamped to the field's "
            "range. */",
            f"static inline {c_type(s.wire)} {fn}_to_raw(float value)",
            "{",
            f"    return ({c_type(s.wire)})crawler_to_raw(value, {f}_PER_UNIT, {f}_RAW_MIN, {f}_RAW_MAX);",
            "}",
            "",
        ]
    return out


def _estop_unpack_and_check(n: str) -> list[str]:
    return [
        "/* Always 0: any intact frame of EStop's id is an EStop, whatever its payload length (the spec's",
        "   one exception to the length rule; a payload is ignored). */",
        f"static inline int {PREFIX}_{n}_unpack({PREFIX}_{n}_t *m, const uint8_t *in, size_t len)",
        "{",
        "    (void)in;",
        "    (void)len;",
        "    m->unused_ = 0;",
        "    return 0;",
        "}",
        "",
        "/* Always CRAWLER_CHECK_OK: an EStop of any length is valid (act on it). */",
        f"static inline int {PREFIX}_{n}_check(const uint8_t *in, size_t len)",
        "{",
        "    (void)in;",
        "    (void)len;",
        "    return CRAWLER_CHECK_OK;",
        "}",
        "",
    ]


def _enum_block(kind: type[enum.IntEnum] | type[enum.IntFlag]) -> list[str]:
    up = re.sub(r"(?<!^)(?=[A-Z])", "_", kind.__name__).upper()
    out = [f"/* {kind.__name__}: {(kind.__doc__ or kind.__name__).strip().splitlines()[0]} */"]
    out += [_define(f"CRAWLER_{up}_{m.name}", f"0x{int(m):X}u") for m in kind]
    return [*out, ""]


_PRELUDE = r"""
#define CRAWLER_ERR_LENGTH (-1)
#define CRAWLER_ERR_VALUE  (-2)
#define CRAWLER_ERR_CRC    (-3)
#define CRAWLER_ERR_COBS   (-4)
#define CRAWLER_ERR_ID     (-5)

/* What the crawler_<message>_check() functions return besides a field's index. */
#define CRAWLER_CHECK_OK (-1)
#define CRAWLER_CHECK_LENGTH 0xFF /* Nack BAD_VALUE's detail for a wrong length */

/* The spec's rounding rule: the integer nearest to value × per_unit, ties away from zero, judged on
   the exact product (a float times a whole per_unit of at most 1000 is exact in a double), clamped
   to [lo, hi]. 0.125 mm at 1/100 is 13; a duty of 0.25 at 1/250 is 63. */
static inline int64_t crawler_to_raw(float value, int32_t per_unit, int64_t lo, int64_t hi)
{
    double q = (double)value * (double)per_unit, whole;
    int64_t r;
    if (!(q > (double)lo)) return lo; /* below, or not a number */
    if (q >= (double)hi) return hi;
    r = (int64_t)q; /* toward zero */
    whole = (double)r;
    if (q - whole >= 0.5) ++r;
    else if (whole - q >= 0.5) --r;
    return r < lo ? lo : (r > hi ? hi : r);
}

/* CAN: arbitration id = message id << 4 | node id (node 0 = broadcast from the host). */
#define CRAWLER_CAN_ID(msg_id, node) ((uint16_t)((((unsigned)(msg_id)) << 4) | ((unsigned)(node) & 0xFu)))
#define CRAWLER_CAN_MSG_ID(can_id) ((uint8_t)(((unsigned)(can_id) >> 4) & 0x7Fu))
#define CRAWLER_CAN_NODE(can_id) ((uint8_t)((unsigned)(can_id) & 0xFu))

static inline void crawler_put_le(uint64_t v, uint8_t *out, size_t n)
{
    size_t i;
    for (i = 0; i < n; ++i) out[i] = (uint8_t)(v >> (8u * i));
}

static inline uint64_t crawler_get_le(const uint8_t *in, size_t n)
{
    uint64_t v = 0;
    size_t i;
    for (i = 0; i < n; ++i) v |= (uint64_t)in[i] << (8u * i);
    return v;
}

static inline int64_t crawler_sign_extend(int64_t raw, unsigned bits)
{
    int64_t sign = (int64_t)1 << (bits - 1u);
    return (raw & sign) ? raw - (sign << 1) : raw;
}

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor. */
static inline uint16_t crawler_crc16(const uint8_t *data, size_t len)
{
    uint16_t crc = 0xFFFFu;
    size_t i;
    unsigned b;
    for (i = 0; i < len; ++i) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (b = 0; b < 8u; ++b)
            crc = (uint16_t)((crc & 0x8000u) ? (((unsigned)crc << 1) ^ 0x1021u) : ((unsigned)crc << 1));
    }
    return crc;
}

/* COBS-encode len bytes (len <= 253) into out; returns the encoded length (len + 1). */
static inline size_t crawler_cobs_encode(const uint8_t *in, size_t len, uint8_t *out)
{
    size_t code_at = 0, o = 1, i;
    uint8_t code = 1;
    for (i = 0; i < len; ++i) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            ++code;
        }
    }
    out[code_at] = code;
    return o;
}

/* COBS-decode len bytes (no delimiter) into out; returns the decoded length or CRAWLER_ERR_COBS. */
static inline int crawler_cobs_decode(const uint8_t *in, size_t len, uint8_t *out)
{
    size_t i = 0, o = 0, k;
    while (i < len) {
        uint8_t code = in[i++];
        if (code == 0 || i + code - 1u > len) return CRAWLER_ERR_COBS;
        for (k = 1; k < code; ++k) {
            if (in[i] == 0) return CRAWLER_ERR_COBS;
            out[o++] = in[i++];
        }
        if (code < 0xFFu && i < len) out[o++] = 0;
    }
    return (int)o;
}

/* A whole serial frame: COBS(id, payload, crc16 little-endian) then 0x00. Returns its length. */
static inline size_t crawler_serial_frame(uint8_t msg_id, const uint8_t *payload, size_t len, uint8_t *out)
{
    uint8_t body[CRAWLER_MAX_PAYLOAD + 3u];
    uint16_t crc;
    size_t n;
    body[0] = msg_id;
    memcpy(body + 1, payload, len);
    crc = crawler_crc16(body, len + 1u);
    body[len + 1u] = (uint8_t)(crc & 0xFFu);
    body[len + 2u] = (uint8_t)(crc >> 8);
    n = crawler_cobs_encode(body, len + 3u, out);
    out[n] = 0;
    return n + 1u;
}

/* Undo crawler_serial_frame (delimiter removed): the message id, and the payload into payload.
   Returns the payload length, or a CRAWLER_ERR_* code. */
static inline int crawler_serial_unframe(const uint8_t *frame, size_t len, uint8_t *msg_id, uint8_t *payload)
{
    uint8_t body[CRAWLER_MAX_FRAME];
    int n;
    if (len > CRAWLER_MAX_FRAME) return CRAWLER_ERR_LENGTH;
    n = crawler_cobs_decode(frame, len, body);
    if (n < 0) return n;
    if (n < 3) return CRAWLER_ERR_LENGTH;
    if (crawler_crc16(body, (size_t)n - 2u) != (uint16_t)(body[n - 2] | (body[n - 1] << 8)))
        return CRAWLER_ERR_CRC;
    *msg_id = body[0];
    memcpy(payload, body + 1, (size_t)n - 3u);
    return n - 3;
}
"""


def export_c_header() -> str:
    """The header's text."""
    kinds: dict[str, type[enum.IntEnum] | type[enum.IntFlag]] = {}
    for msg in MESSAGES:
        for s in msg.FIELDS:
            if s.enum is not None:
                kinds[s.enum.__name__] = s.enum
    lines = [
        "/* crawler firmware protocol — generated by `crawler export c-header`; do not edit.",
        " * The specification: `crawler export spec`; test vectors: `crawler export vectors`. */",
        "#ifndef CRAWLER_PROTOCOL_H",
        "#define CRAWLER_PROTOCOL_H",
        "",
        "#include <stddef.h>",
        "#include <stdint.h>",
        "#include <string.h>",
        "",
        _define("CRAWLER_PROTOCOL_VERSION", f"{PROTOCOL_VERSION}u"),
        _define("CRAWLER_SCHEMA_HASH", f"0x{SCHEMA_HASH:04X}u", "carried in DeviceInfo and Status"),
        _define("CRAWLER_MAX_PAYLOAD", "8u"),
        _define("CRAWLER_MAX_FRAME", f"{MAX_FRAME}u", "a COBS frame without its 0x00 delimiter"),
        _PRELUDE,
    ]
    for kind in kinds.values():
        lines += _enum_block(kind)
    for msg in MESSAGES:
        lines += _message_block(msg)
    lines += ["#endif /* CRAWLER_PROTOCOL_H */", ""]
    return "\n".join(lines)
