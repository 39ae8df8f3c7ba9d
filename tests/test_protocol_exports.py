"""The exported spec, vectors, DBC and C header agree with the codec."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cantools
import pytest

import firmware_protocol as fp
from firmware_protocol.export.c_header import c_field, c_name, export_c_header
from firmware_protocol.export.dbc import export_dbc
from firmware_protocol.export.spec import export_spec
from firmware_protocol.export.vectors import VECTORS_PATH, export_vectors

ROOT = Path(__file__).resolve().parent.parent
VECTORS = json.loads(VECTORS_PATH.read_text())


def test_written_spec_is_what_the_code_generates() -> None:
    committed = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    assert committed == export_spec(), (
        "docs/protocol.md is stale: run `crawler export spec -o docs/protocol.md`"
    )


def test_spec_documents_every_message_and_field() -> None:
    text = export_spec()
    assert f"0x{fp.SCHEMA_HASH:04X}" in text
    for msg in fp.MESSAGES:
        assert f"### {msg.__name__} — 0x{msg.ID:02X}" in text
        for spec in msg.FIELDS:
            assert f"`{spec.name}`" in text


def test_committed_vectors_are_what_the_code_generates() -> None:
    assert VECTORS_PATH.read_text() == export_vectors(), "vectors.json is stale: run `crawler export vectors`"


@pytest.mark.parametrize("vector", VECTORS["vectors"], ids=lambda v: v["name"])
def test_vectors_decode_back_to_their_fields(vector: dict) -> None:  # type: ignore[type-arg]
    cls = fp.DECODERS[vector["id"]]
    from_payload = cls.decode(bytes.fromhex(vector["payload_hex"]))
    assert from_payload.fields_dict() == vector["fields"]
    assert cls.from_raw(**vector["raw"]) == from_payload
    node, from_can = fp.decode_can(fp.CanFrame(vector["can_id"], bytes.fromhex(vector["can_data_hex"])))
    assert node == VECTORS["can_node"] and from_can == from_payload
    assert fp.decode_frame(bytes.fromhex(vector["serial_frame_hex"])[:-1]) == from_payload


def test_dbc_loads_in_cantools_and_decodes_our_frames() -> None:
    db = cantools.database.load_string(export_dbc(node=1), "dbc")
    assert len(db.messages) == len(fp.MESSAGES)
    for vector in VECTORS["vectors"]:
        cls = fp.DECODERS[vector["id"]]
        frame = fp.encode_can(cls.from_raw(**vector["raw"]), node=1)
        decoded = db.decode_message(frame.arbitration_id, frame.data, decode_choices=False)
        for name, value in vector["fields"].items():
            assert decoded[name] == pytest.approx(value, abs=1e-9), (vector["name"], name)
        if cls.FIELDS:  # and cantools encodes them back to the same bytes
            assert db.encode_message(frame.arbitration_id, vector["fields"]) == frame.data


def test_dbc_for_another_node_moves_every_id() -> None:
    db = cantools.database.load_string(export_dbc(node=5), "dbc")
    assert db.get_message_by_name("Telemetry").frame_id == (fp.Telemetry.ID << 4) | 5


def _c_literal(value: int) -> str:
    return f"({value + 1}LL - 1)" if value < -(2**31) + 1 else str(value)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_c_header_compiles_and_encodes_every_vector_byte_for_byte(tmp_path: Path) -> None:
    (tmp_path / "crawler_protocol.h").write_text(export_c_header())
    body = []
    for i, v in enumerate(VECTORS["vectors"]):
        cls = fp.DECODERS[v["id"]]
        n = c_name(cls)
        member = {f.name: c_field(f) for f in cls.FIELDS}
        init = ", ".join(f".{member[k]} = {_c_literal(r)}" for k, r in v["raw"].items()) or ".unused_ = 0"
        same = " || ".join(f"back.{member[k]} != m.{member[k]}" for k in v["raw"]) or "0"
        body.append(f"""
    {{
        crawler_{n}_t m = {{ {init} }}, back;
        uint8_t payload[8] = {{0}}, frame[32];
        size_t len = crawler_serial_frame(CRAWLER_ID_{n.upper()}, (crawler_{n}_pack(&m, payload), payload),
                                          CRAWLER_SIZE_{n.upper()}, frame);
        uint8_t id = 0, again[8];
        int plen;
        report({i}, "payload", payload, CRAWLER_SIZE_{n.upper()});
        report({i}, "frame", frame, len);
        printf("%d can_id %u\\n", {i}, (unsigned)CRAWLER_CAN_ID(CRAWLER_ID_{n.upper()}, 1));
        plen = crawler_serial_unframe(frame, len - 1u, &id, again);
        if (plen != (int)CRAWLER_SIZE_{n.upper()} || id != CRAWLER_ID_{n.upper()}) return 10;
        if (crawler_{n}_unpack(&back, again, (size_t)plen) != 0) return 11;
        if ({same}) return 12;
    }}""")
    program = (
        '#include "crawler_protocol.h"\n#include <stdio.h>\n'
        "static void report(int i, const char *what, const uint8_t *b, size_t n) {\n"
        '    size_t k; printf("%d %s ", i, what);\n'
        '    for (k = 0; k < n; ++k) printf("%02x", b[k]);\n    printf("\\n");\n}\n'
        "int main(void) {" + "".join(body) + "\n    return 0;\n}\n"
    )
    (tmp_path / "vectors.c").write_text(program)
    exe = tmp_path / "vectors"
    subprocess.run(
        ["gcc", "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-o", str(exe), "vectors.c"],
        cwd=tmp_path,
        check=True,
        capture_output=True,
        text=True,
    )
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.splitlines()
    got: dict[tuple[int, str], str] = {}
    for line in out:
        i, what, value = line.split(" ", 2)
        got[(int(i), what)] = value
    for i, v in enumerate(VECTORS["vectors"]):
        assert got[(i, "payload")] == v["payload_hex"], v["name"]
        assert got[(i, "frame")] == v["serial_frame_hex"], v["name"]
        assert int(got[(i, "can_id")]) == v["can_id"], v["name"]


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_c_unpack_rejects_what_python_rejects(tmp_path: Path) -> None:
    (tmp_path / "crawler_protocol.h").write_text(export_c_header())
    (tmp_path / "bad.c").write_text(
        '#include "crawler_protocol.h"\n'
        "int main(void) {\n"
        "    crawler_setpoint_t s; crawler_nack_t n; crawler_status_t st;\n"
        "    const uint8_t bad_servo[4] = {9, 0, 0, 0}, bad_code[4] = {0x25, 1, 200, 0};\n"
        "    const uint8_t bad_flag[8] = {0x01, 0xf0, 0, 0, 0, 0, 0, 0};\n"
        "    if (crawler_setpoint_unpack(&s, bad_servo, 4) != CRAWLER_ERR_VALUE) return 1;\n"
        "    if (crawler_setpoint_unpack(&s, bad_servo, 3) != CRAWLER_ERR_LENGTH) return 2;\n"
        "    if (crawler_nack_unpack(&n, bad_code, 4) != CRAWLER_ERR_VALUE) return 3;\n"
        "    if (crawler_status_unpack(&st, bad_flag, 8) != CRAWLER_ERR_VALUE) return 4;\n"
        "    return 0;\n}\n"
    )
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Werror", "-o", "bad", "bad.c"], cwd=tmp_path, check=True)
    assert subprocess.run([str(tmp_path / "bad")]).returncode == 0
    for payload, cls in ((bytes([9, 0, 0, 0]), fp.Setpoint), (bytes([0x25, 1, 200, 0]), fp.Nack)):
        with pytest.raises(fp.FieldValueError):
            cls.decode(payload)


def test_refusal_vectors_are_what_the_host_s_reference_device_answers() -> None:
    for v in VECTORS["refusals"]:
        payload = bytes.fromhex(v["payload_hex"])
        # the serial frame is intact (COBS and CRC right) and carries that id and payload: the codec
        # refuses it (the error keeps both for the device's reply), or it is a device → host message
        try:
            msg = fp.decode_frame(bytes.fromhex(v["serial_frame_hex"])[:-1])
        except fp.RemoteProtocolError as refused:
            assert (refused.message_id, refused.payload) == (v["id"], payload), v["name"]
        else:
            assert v["id"] == msg.ID and msg.DIRECTION is fp.Direction.DEVICE_TO_HOST, v["name"]
        if v["answer"] == "estop":
            assert v["id"] == fp.EStop.ID
            continue
        nack = fp.refusal_for(v["id"], payload)
        assert (nack.fields_dict() | {"message": "Nack"} if nack else "dropped") == v["answer"], v["name"]
    names = {v["name"] for v in VECTORS["refusals"]}
    assert {"EStop/long", "Start/servo_mask", "ConfigureWatchdog/timeout_ms", "StageShape/duty"} - names == {
        "Start/servo_mask"  # a u8 mask has no value out of its range
    }


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_c_header_checks_name_the_field_and_round_as_the_vectors_say(tmp_path: Path) -> None:
    """The header's _check() gives every refusal vector's Nack detail, and its _to_raw() every
    rounding vector's raw value: an implementation apart from the Python codec that made them."""
    (tmp_path / "crawler_protocol.h").write_text(export_c_header())
    body = []
    for i, v in enumerate(VECTORS["refusals"]):
        cls = fp.DECODERS.get(v["id"])
        if cls is None or cls.DIRECTION is not fp.Direction.HOST_TO_DEVICE:
            continue
        payload = bytes.fromhex(v["payload_hex"])
        data = ", ".join(str(b) for b in payload) or "0"
        body.append(
            f'    {{ static const uint8_t p[] = {{{data}}}; printf("r{i} %d\\n", '
            f"crawler_{c_name(cls)}_check(p, {len(payload)}u)); }}"
        )
    for i, v in enumerate(VECTORS["rounding"]):
        cls = next(m for m in fp.MESSAGES if m.__name__ == v["message"])
        spec = next(s for s in cls.FIELDS if s.name == v["field"])
        body.append(
            f'    printf("t{i} %ld\\n", (long)crawler_{c_name(cls)}_{spec.name}_to_raw({v["value"]!r}f));'
        )
    program = (
        '#include "crawler_protocol.h"\n#include <stdio.h>\nint main(void) {\n'
        + "\n".join(body)
        + "\n    return 0;\n}\n"
    )
    (tmp_path / "t.c").write_text(program)
    subprocess.run(
        ["gcc", "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-o", "t", "t.c"],
        cwd=tmp_path,
        check=True,
        capture_output=True,
    )
    got = dict(
        line.split()
        for line in subprocess.run(
            [str(tmp_path / "t")], check=True, capture_output=True, text=True
        ).stdout.splitlines()
    )
    checked = 0
    for i, v in enumerate(VECTORS["refusals"]):
        if f"r{i}" not in got:
            continue
        answer = v["answer"]
        if isinstance(answer, dict):  # an acked command: its BAD_VALUE detail
            assert int(got[f"r{i}"]) == answer["detail"], v["name"]
        elif answer == "dropped":  # an unacked message: invalid, whatever the field
            assert int(got[f"r{i}"]) != -1, v["name"]
        else:  # an EStop of any length: valid, to act on
            assert answer == "estop" and int(got[f"r{i}"]) == -1, v["name"]
        checked += 1
    assert checked > 30
    for i, v in enumerate(VECTORS["rounding"]):
        assert int(got[f"t{i}"]) == v["raw"], (v["message"], v["field"], v["value"])


def test_bad_frame_vectors_are_what_the_decoder_drops_and_counts() -> None:
    for v in VECTORS["bad_frames"]:
        decoder = fp.SerialDecoder()
        decoder.feed(bytes.fromhex(v["bytes_hex"]))
        got = [type(m).__name__ for m in decoder.messages()]
        framing = sum(1 for e in decoder.errors if e.error.message_id is None)  # not intact
        assert (decoder.frames_bad, framing) == (v["frames_bad"], v["framing_errors"]), v["name"]
        assert got == ([v["then"]] if "then" in v else []), v["name"]
