"""Fuzzing the decoders: random, truncated and bit-flipped inputs for serial and CAN.

Only the package's own protocol errors may come out, every input is consumed (no hang), and a
valid frame after the garbage is always recovered. The suite feeds a hundred thousand of each
(about a second apiece); `python bench/fuzz_bench.py` runs the same fuzzers over a million each,
with the same seeds, so its inputs begin with the suite's.
"""

from __future__ import annotations

import random

import firmware_protocol as fp
from firmware_protocol.export.vectors import vector_messages

N_INPUTS = 100_000  # each, in the suite; bench/fuzz_bench.py feeds 1,000,000
VALID = [msg for _, msg, _ in vector_messages()]
FRAMES = [fp.encode_frame(m) for m in VALID]


def _mutations(rng: random.Random, n: int) -> list[bytes]:
    """n inputs: a third random bytes, a third truncated frames, a third frames with bits flipped."""
    out = []
    for i in range(n):
        kind = i % 3
        if kind == 0:
            data = rng.randbytes(rng.randrange(0, 24))
        else:
            frame = bytearray(rng.choice(FRAMES))
            if kind == 1:
                frame = frame[: rng.randrange(0, len(frame))]
            else:
                for _ in range(rng.randrange(1, 4)):
                    frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
            data = bytes(frame)
        out.append(data)
    return out


def fuzz_serial(n_inputs: int, seed: int = 20261213) -> int:
    """Feed `n_inputs` bad inputs (a multiple of 50,000), each followed by a delimiter and a valid
    frame; every valid frame must come out. Returns how many frames the decoder counted bad."""
    rng = random.Random(seed)
    decoder = fp.SerialDecoder(max_errors_kept=0)
    recovered = 0
    batch = 50_000
    for start in range(0, n_inputs, batch):
        for i, garbage in enumerate(_mutations(rng, batch)):
            good_msg = VALID[(start + i) % len(VALID)]
            # Garbage, then a delimiter (a sender resynchronises with one), then a valid frame.
            decoder.feed(garbage)
            decoder.feed(b"\x00" + FRAMES[(start + i) % len(FRAMES)])
            *_, last = [None, *decoder.events()]
            assert isinstance(last, fp.Decoded) and last.message == good_msg, (garbage, last)
            recovered += 1
    assert recovered == n_inputs
    assert decoder.frames_bad > n_inputs // 2  # most garbage really was rejected, not ignored
    return decoder.frames_bad


def test_serial_decoder_survives_a_hundred_thousand_bad_inputs() -> None:
    fuzz_serial(N_INPUTS)


def test_serial_second_frame_after_undelimited_garbage_is_recovered() -> None:
    rng = random.Random(7)
    for garbage in _mutations(rng, 20_000):
        decoder = fp.SerialDecoder()
        decoder.feed(garbage + FRAMES[0] + FRAMES[1])
        msgs = list(decoder.messages())
        assert msgs[-1] == VALID[1]


def fuzz_can(n_inputs: int, seed: int = 42) -> int:
    """Decode `n_inputs` bad CAN frames, each followed by a valid one that must decode. Returns how
    many bad frames were rejected with a RemoteProtocolError."""
    rng = random.Random(seed)
    valid_frames = [fp.encode_can(m, 1) for m in VALID]
    rejected = 0
    for i in range(n_inputs):
        kind = i % 3
        if kind == 0:
            frame = fp.CanFrame(rng.randrange(0x800), rng.randbytes(rng.randrange(0, 9)))
        elif kind == 1:
            f = rng.choice(valid_frames)
            frame = fp.CanFrame(f.arbitration_id, f.data[: rng.randrange(0, max(1, len(f.data)))])
        else:
            f = rng.choice(valid_frames)
            data = bytearray(f.data)
            if data and rng.random() < 0.7:
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
                ident = f.arbitration_id
            else:
                ident = f.arbitration_id ^ (1 << rng.randrange(11))
            frame = fp.CanFrame(ident, bytes(data), is_extended_id=rng.random() < 0.01)
        try:
            fp.decode_can(frame)
        except fp.RemoteProtocolError:
            rejected += 1
        # The next valid frame always decodes: the CAN decoder keeps no state.
        good = valid_frames[i % len(valid_frames)]
        assert fp.decode_can(good)[1] == VALID[i % len(VALID)]
    assert rejected > n_inputs // 4
    return rejected


def test_can_decoder_survives_a_hundred_thousand_bad_frames() -> None:
    fuzz_can(N_INPUTS)
