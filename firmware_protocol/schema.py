"""How messages are declared, validated and laid out on the wire.

A message is a frozen keyword-only dataclass whose fields are declared with `wire(...)`: a wire
type (width in bits, signed or not), a fixed-point scale, a unit and a valid range. Fields are packed
least-significant bit first, in declaration order, into a little-endian payload of at most 8 bytes
(the same layout a DBC file calls Intel byte order), so every message fits one classic CAN frame.

The payload codec is compiled per message into a flat table of (name, shift, mask, ...) at import.
"""

from __future__ import annotations

import enum
import hashlib
import math
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field, fields
from fractions import Fraction
from typing import Any, ClassVar, TypeVar, dataclass_transform

from firmware_protocol.errors import FieldValueError, FrameLengthError, LocalProtocolError

__all__ = [
    "I8",
    "I16",
    "I24",
    "I32",
    "U2",
    "U4",
    "U6",
    "U8",
    "U12",
    "U16",
    "U24",
    "U32",
    "Direction",
    "FieldSpec",
    "Message",
    "WireType",
    "message",
    "to_raw",
    "wire",
]

MAX_PAYLOAD = 8


@dataclass(frozen=True, slots=True)
class WireType:
    """An integer on the wire: `bits` wide, two's complement when `signed`."""

    bits: int
    signed: bool

    @property
    def name(self) -> str:
        return f"{'i' if self.signed else 'u'}{self.bits}"

    @property
    def raw_min(self) -> int:
        return -(1 << (self.bits - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.bits - 1)) - 1 if self.signed else (1 << self.bits) - 1


U2, U4, U6, U8, U12, U16, U24, U32 = (WireType(b, False) for b in (2, 4, 6, 8, 12, 16, 24, 32))


def to_raw(value: float, per_unit: int) -> int:
    """The raw value of a physical `value` on a field of `per_unit` raw units per unit: the integer
    nearest to value × per_unit, ties away from zero, judged on the exact product (the spec's one
    rounding rule: 0.125 mm at 0.01 mm is 13, a duty of 0.25 at 0.004 is 63).

    The product is exact in binary64 for every field of this protocol except near a tie, where it is
    recomputed as a fraction (the float's exact binary value times an integer)."""
    q = value * per_unit
    whole = math.floor(abs(q))
    if abs(abs(q) - whole - 0.5) > 1e-6:  # not near a tie: the nearest integer is q's
        return round(q)
    exact = Fraction(value) * per_unit
    n = math.floor(abs(exact) + Fraction(1, 2))
    return n if exact >= 0 else -n


I8, I16, I24, I32 = (WireType(b, True) for b in (8, 16, 24, 32))


class Direction(enum.Enum):
    HOST_TO_DEVICE = "host → device"
    DEVICE_TO_HOST = "device → host"


@dataclass(frozen=True, slots=True)
class FieldSpec:
    """One field: its wire type, physical value = raw × scale, valid physical range and meaning."""

    name: str
    wire: WireType
    scale: float
    unit: str
    lo: float
    hi: float
    doc: str
    enum: type[enum.IntEnum] | type[enum.IntFlag] | None
    shift: int = 0  # bit offset in the payload, set when the message is laid out
    raw_range: tuple[int, int] = (0, 0)  # the valid range in wire units, set with the layout
    per_unit: int = 1  # raw units per physical unit: every scale is 1/per_unit, exactly

    def to_raw(self, value: float) -> int:
        """`value`'s raw wire value, by the spec's rounding rule (integers pass as they are)."""
        return value if self.is_integer else to_raw(value, self.per_unit)  # type: ignore[return-value]

    def from_raw(self, raw: int) -> float:
        """The physical value of `raw`: raw / per_unit, correctly rounded (raw × 0.01 is not)."""
        return raw if self.is_integer else raw / self.per_unit

    @property
    def is_integer(self) -> bool:
        return self.scale == 1

    @property
    def mask(self) -> int:
        return (1 << self.wire.bits) - 1

    def check(self, owner: str, value: object) -> None:
        """Raise LocalProtocolError naming the field if `value` is not a valid value of it."""
        label = f"{owner}.{self.name}"
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise LocalProtocolError(f"{label} must be a number, not {value!r}")
        if self.is_integer and not isinstance(value, int):
            raise LocalProtocolError(f"{label} must be an integer, not {value!r}")
        # Compared in wire units: a value is valid when what would be sent is within range.
        raw_lo, raw_hi = self.raw_range
        if not math.isfinite(value) or not raw_lo <= self.to_raw(value) <= raw_hi:
            raise LocalProtocolError(
                f"{label} = {value!r} is out of range {_fmt(self.lo)}..{_fmt(self.hi)}"
                + (f" {self.unit}" if self.unit else "")
            )
        if self.enum is not None:
            try:
                _to_enum(self.enum, int(value))
            except ValueError:
                raise LocalProtocolError(f"{label} = {value!r} is not a {self.enum.__name__}") from None


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def _to_enum(kind: type[enum.IntEnum] | type[enum.IntFlag], raw: int) -> Any:
    """The member of `kind` for `raw`; ValueError for a value (or a flag bit) it does not define."""
    if issubclass(kind, enum.IntFlag):
        if raw & ~_flag_mask(kind):
            raise ValueError(f"{raw:#x} sets bits {kind.__name__} does not define")
        return kind(raw)
    return kind(raw)


_FLAG_MASKS: dict[type[enum.IntFlag], int] = {}


def _flag_mask(flag: type[enum.IntFlag]) -> int:
    mask = _FLAG_MASKS.get(flag)
    if mask is None:
        mask = _FLAG_MASKS[flag] = sum(int(m) for m in flag)
    return mask


class _EnumDecoder:
    """raw → enum member, memoised (constructing IntFlag members is slow, lookups are not)."""

    __slots__ = ("cache", "kind")

    def __init__(self, kind: type[enum.IntEnum] | type[enum.IntFlag]) -> None:
        self.kind = kind
        self.cache: dict[int, Any] = {}

    def __call__(self, raw: int) -> Any:
        member = self.cache.get(raw)
        if member is None:
            member = self.cache[raw] = _to_enum(self.kind, raw)
        return member


def wire(
    wire_type: WireType,
    *,
    scale: float = 1,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    doc: str,
    enum: type[enum.IntEnum] | type[enum.IntFlag] | None = None,
) -> Any:
    """Declare a message field (a required dataclass field carrying its wire description)."""
    return field(
        metadata={"wire": (wire_type, scale, unit, lo, hi, doc, enum)},
    )


class Message:
    """Base of every protocol message. Subclasses are made with `@message(...)`."""

    ID: ClassVar[int]
    DIRECTION: ClassVar[Direction]
    ACKED: ClassVar[bool]
    FIELDS: ClassVar[tuple[FieldSpec, ...]]
    SIZE: ClassVar[int]
    __slots__ = ()

    def __post_init__(self) -> None:
        # A plain number inside the field's physical range always rounds into its raw range: that
        # is the common case, taken without the full check (a device builds thousands a second).
        # So is a member of the field's own enumeration (for flags: setting only the bits it defines).
        for name, is_int, lo, hi, spec, kind, undefined in self._CHECK:
            value = getattr(self, name)
            if type(value) is kind:
                if not value & undefined:
                    continue
            elif (
                type(value) is not bool
                and (isinstance(value, int) or (not is_int and isinstance(value, float)))
                and lo <= value <= hi
            ):
                continue
            spec.check(type(self).__name__, value)  # the rest: accepted, or an error naming the field

    def encode(self) -> bytes:
        """The payload bytes of this message."""
        packed = 0
        for name, shift, mask, per_unit, is_int in self._ENCODE:
            value = getattr(self, name)
            raw = value if is_int else to_raw(value, per_unit)
            packed |= (raw & mask) << shift
        return packed.to_bytes(self.SIZE, "little")

    @classmethod
    def decode(cls: type[M], payload: bytes) -> M:
        """The message these payload bytes carry; RemoteProtocolError if they are not one."""
        if len(payload) != cls.SIZE:
            raise FrameLengthError(f"{cls.__name__} payload is {len(payload)} bytes, expected {cls.SIZE}")
        packed = int.from_bytes(payload, "little")
        # Raw values are integers of the right width by construction, so only the range and the
        # enumeration need checking: the object is built without re-running __post_init__.
        msg = object.__new__(cls)
        for name, shift, mask, sign_bit, raw_lo, raw_hi, per_unit, convert in cls._DECODE:
            raw = (packed >> shift) & mask
            if raw & sign_bit:
                raw -= mask + 1
            if not raw_lo <= raw <= raw_hi:
                raise FieldValueError(cls._out_of_range(name, raw), field=name)
            if convert is None:
                value: Any = raw / per_unit
            elif convert is int:
                value = raw
            else:
                try:
                    value = convert(raw)
                except ValueError as exc:
                    raise FieldValueError(f"{cls.__name__}.{name}: {exc}", field=name) from None
            object.__setattr__(msg, name, value)
        return msg

    @classmethod
    def first_invalid_field(cls, payload: bytes) -> int | None:
        """Index of the first field whose raw value is out of range or not in its enumeration, in a
        payload of the right size (None if every field is valid)."""
        try:
            cls.decode(payload)
        except FieldValueError as exc:
            return next((i for i, s in enumerate(cls.FIELDS) if s.name == exc.field), None)
        return None

    @classmethod
    def _out_of_range(cls, name: str, raw: int) -> str:
        spec = next(s for s in cls.FIELDS if s.name == name)
        value = spec.from_raw(raw)
        return f"{cls.__name__}.{name} = {value!r} is out of range {_fmt(spec.lo)}..{_fmt(spec.hi)}" + (
            f" {spec.unit}" if spec.unit else ""
        )

    @classmethod
    def from_raw(cls: type[M], **raw: int) -> M:
        """The message whose fields have these raw wire values (physical = raw × scale)."""
        return cls(**{s.name: s.from_raw(raw[s.name]) for s in cls.FIELDS})

    def fields_dict(self) -> dict[str, Any]:
        """Field values by name (enums as plain ints), for JSON."""
        return {spec.name: _plain(getattr(self, spec.name)) for spec in self.FIELDS}

    # Filled in by @message: flat tables that make the codec a single loop.
    _ENCODE: ClassVar[tuple[tuple[str, int, int, int, bool], ...]]
    _CHECK: ClassVar[tuple[tuple[str, bool, float, float, FieldSpec, Any, int], ...]]  # Any: an enum or None
    _DECODE: ClassVar[tuple[tuple[str, int, int, int, int, int, int, Any], ...]]


def _fast_enum(spec: FieldSpec) -> tuple[type | None, int]:
    """The enumeration whose members `Message.__post_init__` accepts at once, and the bits a member
    must not set: none for an IntEnum (its members are its values), those a flag type leaves
    undefined (a pseudo-member such as `ServoFlags(0x40)` is not a valid value); no type for a
    plain field."""
    if spec.enum is None:
        return (None, 0)
    widest = _flag_mask(spec.enum) if issubclass(spec.enum, enum.IntFlag) else max(spec.enum)
    if not (spec.raw_range[0] <= min(int(m) for m in spec.enum) and widest <= spec.raw_range[1]):
        raise TypeError(f"{spec.name}: {spec.enum.__name__} has values outside {spec.wire.name}")
    if issubclass(spec.enum, enum.IntFlag):
        return (spec.enum, ~_flag_mask(spec.enum))
    return (spec.enum, 0)


def _fast_range(spec: FieldSpec) -> tuple[float, float]:
    """The physical values `Message.__post_init__` accepts without the full check: those inside the
    field's raw range (an empty range for an enumeration's field, whose members need checking)."""
    if spec.enum is not None:
        return (math.inf, -math.inf)
    return (spec.raw_range[0] / spec.per_unit, spec.raw_range[1] / spec.per_unit)


def _plain(value: Any) -> Any:
    return int(value) if isinstance(value, enum.IntEnum | enum.IntFlag) else value


M = TypeVar("M", bound=Message)


@dataclass_transform(kw_only_default=True, frozen_default=True, field_specifiers=(wire,))
def message(msg_id: int, direction: Direction, *, acked: bool = False) -> Callable[[type[M]], type[M]]:
    """Class decorator: make `cls` a frozen keyword-only message dataclass and lay out its fields."""
    if not 0 <= msg_id <= 0x7F:
        raise ValueError(f"message id {msg_id:#x} does not fit 7 bits")

    def decorate(cls: type[M]) -> type[M]:
        cls = dataclass(frozen=True, kw_only=True, slots=True)(cls)
        specs: list[FieldSpec] = []
        shift = 0
        for f in fields(cls):  # type: ignore[arg-type]
            if "wire" not in f.metadata or f.default is not MISSING:
                raise TypeError(f"{cls.__name__}.{f.name} must be declared with wire(...)")
            wt, scale, unit, lo, hi, doc, enum_type = f.metadata["wire"]
            lo = wt.raw_min * scale if lo is None else lo
            hi = wt.raw_max * scale if hi is None else hi
            if lo < wt.raw_min * scale or hi > wt.raw_max * scale:
                raise TypeError(f"{cls.__name__}.{f.name}: range {lo}..{hi} does not fit {wt.name}×{scale}")
            per_unit = round(1 / scale)
            if scale != 1 and abs(per_unit * scale - 1) > 1e-12:
                raise TypeError(f"{cls.__name__}.{f.name}: scale {scale} is not 1/n for a whole n")
            raw_range = (math.ceil(lo * per_unit - 1e-9), math.floor(hi * per_unit + 1e-9))
            specs.append(
                FieldSpec(f.name, wt, scale, unit, lo, hi, doc, enum_type, shift, raw_range, per_unit)
            )
            shift += wt.bits
        if shift % 8 or shift > 8 * MAX_PAYLOAD:
            raise TypeError(f"{cls.__name__} is {shift} bits: must be whole bytes, at most {MAX_PAYLOAD}")
        cls.ID = msg_id
        cls.DIRECTION = direction
        cls.ACKED = acked
        cls.FIELDS = tuple(specs)
        cls.SIZE = shift // 8
        cls._ENCODE = tuple((s.name, s.shift, s.mask, s.per_unit, s.is_integer) for s in specs)
        cls._CHECK = tuple((s.name, s.is_integer, *_fast_range(s), s, *_fast_enum(s)) for s in specs)
        cls._DECODE = tuple(
            (
                s.name,
                s.shift,
                s.mask,
                (1 << (s.wire.bits - 1)) if s.wire.signed else 0,
                *s.raw_range,
                s.per_unit,
                _EnumDecoder(s.enum) if s.enum is not None else (int if s.is_integer else None),
            )
            for s in specs
        )
        return cls

    return decorate


def schema_text(messages: tuple[type[Message], ...]) -> str:
    """A canonical text of every message definition: what the schema hash is computed over."""
    lines = []
    for msg in sorted(messages, key=lambda m: m.ID):
        parts = [f"{msg.ID:02x} {msg.__name__} {msg.DIRECTION.name}{' ACKED' if msg.ACKED else ''}"]
        for s in msg.FIELDS:
            lo, hi = s.raw_range  # raw integers: no float formatting in the hash's input
            parts.append(f"{s.name}:{s.wire.name}*{s.scale!r}[{lo},{hi}]{s.unit}")
            if s.enum is not None:
                parts.append(",".join(f"{m.name}={int(m)}" for m in s.enum))
        lines.append(" ".join(parts))
    return "\n".join(lines) + "\n"


def schema_hash(messages: tuple[type[Message], ...]) -> int:
    """16-bit hash of the message definitions (the first two bytes of SHA-256, big-endian)."""
    digest = hashlib.sha256(schema_text(messages).encode()).digest()
    return int.from_bytes(digest[:2], "big")
