"""An example servo family: two servos behind a microcontroller that speaks lines of text at
115,200 baud (what a lab's own board might do). The host side is a `servo.ServoBus`; the emulator a
`servo.ServoEmulator` on a pty. docs/servos.md ("Writing a family") walks through it.

    host → device                       device → host
    I                                   ID textservo 1 watchdog_ms=200
    E 1 | E 0                           OK          (torque on / off)
    G <goal> <goal> <speed> <speed>     P <pos> <pos> <mA> <mA> <flags>
    R                                   P …         (read only)

Positions in milli-revolutions, speeds in milli-revolutions a second. The board stops both
servos (torque off) when no line has come for 200 ms while they are on: its watchdog.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import serial

from hal.servo import plugin as servo  # everything a family needs, in one module

OPTIONS = {
    "mm_per_rev": "slider mm per servo revolution",
    "rate": "goals a second",
    "plant": "an emulator's plant channel",
    "speed": "an emulator's time scale",
}
WATCHDOG_S = 0.2


class TextServoBus(servo.ServoBus):
    def __init__(self, port: str) -> None:
        self.name, self.port_name, self.port = f"textservo:{port}", port, None
        self.last: servo.Feedback | None = None

    def _ask(self, line: str) -> str:
        assert self.port is not None
        try:
            self.port.reset_input_buffer()  # a late answer must not be taken for this one
            self.port.write(line.encode() + b"\n")
            answer = self.port.readline().decode(errors="replace").strip()
        except (serial.SerialException, OSError) as exc:
            raise servo.LinkError(f"{self.name}: {exc}") from exc
        if not answer:
            raise servo.LinkError(f"{self.name}: no answer to {line.split()[0]!r} within 50 ms")
        return answer

    def open(self) -> servo.BusFacts:
        try:  # a blocking read with a timeout: never poll a port in a loop under the bus thread
            self.port = serial.Serial(self.port_name, 115200, timeout=0.05)
        except (serial.SerialException, OSError) as exc:
            raise servo.LinkError(f"{self.name}: {exc}") from exc
        ident = self._ask("I").split()
        if ident[:2] != ["ID", "textservo"]:
            raise servo.DeviceUriError(f"{self.name}: not a textservo board (it said {' '.join(ident)!r})")
        anywhere, inf = (-math.inf, math.inf), (math.inf, math.inf)  # no limits of its own
        return servo.BusFacts(
            f"textservo {ident[2]}", (anywhere,) * 2, inf, inf, True, servo.Watchdog(WATCHDOG_S)
        )

    def enable(self, hold_rev: servo.FloatArray) -> None:
        self.cycle(hold_rev, hold_rev, 1.0)  # hold where they are, then torque on
        self._ask("E 1")

    def cycle(
        self, goal_rev: servo.FloatArray | None, now_rev: Any = None, reach_s: float = 0.0
    ) -> servo.Feedback:
        if goal_rev is None or now_rev is None:
            line = "R"
        else:
            speed = np.abs(np.asarray(goal_rev) - now_rev) / max(reach_s, 1e-3)
            line = "G " + " ".join(f"{round(x * 1000)}" for x in (*goal_rev, *speed))
        words = self._ask(line).split()
        if words[:1] != ["P"] or len(words) != 6:
            if self.last is None:
                raise servo.LinkError(f"{self.name}: bad answer {' '.join(words)!r}")
            return servo.Feedback(
                self.last.position_rev, self.last.current_a, self.last.load_pct, fresh=False
            )
        pos = np.array([float(w) / 1000 for w in words[1:3]])
        current = np.array([float(w) / 1000 for w in words[3:5]])
        self.last = servo.Feedback(pos, current, np.full(2, math.nan))
        return self.last

    def disable(self) -> None:
        try:
            if self.port is not None and self.port.is_open:
                self._ask("E 0")
        except Exception:  # best effort, on every exit path: the board's watchdog is the backstop
            pass

    def close(self) -> None:
        if self.port is not None:
            self.port.close()


def parse_uri(text: str) -> dict[str, Any]:
    port, opts = servo.parse_query(text, "textservo", OPTIONS)
    if not port:
        raise servo.DeviceUriError(f"device {text!r}: expected textservo:PORT")
    mm = servo.floats(opts.get("mm_per_rev", "250"), "mm_per_rev", 2, text)
    return {
        "port": port,
        "mapping": servo.SliderMapping(mm, (1.0, 1.0), (0.0, 0.0)),
        "plant": opts.get("plant"),
        "rate_hz": float(opts.get("rate", "100")),
        "speed": float(opts.get("speed", "1")),
    }


def open_robot(text: str, limits: Any = None, **robot_options: Any) -> Any:
    cfg = parse_uri(text)
    return servo.connect(
        TextServoBus(cfg["port"]),
        text,
        cfg["mapping"],
        limits,
        plant=cfg["plant"],
        speed=cfg["speed"],
        rate_hz=cfg["rate_hz"],
        **robot_options,
    )


class TextServoEmulator(servo.SerialServoEmulator):
    """Two servos and their board on a pty, over the sim crawler (`crawler emulate --kind textservo`);
    the base carries the pty and the wire's timing at `baudrate`."""

    baudrate = 115200

    def __init__(self, spec: str, make_plant: Any, *, speed: float = 1.0, events: Any = None) -> None:
        if spec:
            raise servo.DeviceUriError(f"--kind textservo {spec!r}: this emulator takes no options")
        super().__init__(make_plant, link=None, n_servos=2, speed=speed, events=events)
        self.mapping = servo.SliderMapping((250.0, 250.0), (1.0, 1.0), (0.0, 0.0))
        self.goal_rev, self.speed_rev_s = np.zeros(2), np.full(2, np.inf)
        self.pos_rev, self.current_a, self.heard_s = np.zeros(2), np.zeros(2), 0.0

    def describe(self) -> str:  # the base adds the plant channel and the time scale
        return self.device_uri("textservo")

    def targets(self) -> tuple[servo.FloatArray, servo.FloatArray]:
        return self.mapping.to_m(self.goal_rev), self.speed_rev_s * 0.25  # rev/s × 250 mm/rev in m/s

    def on_reset(self) -> None:  # a new plant: hold where its sliders are
        self.goal_rev = self.mapping.to_rev(self.plant.state().position_m)

    def after_block(self, blk: servo.PlantBlock) -> None:
        self.pos_rev = self.mapping.to_rev(np.asarray(blk.position_m)[-1])
        self.current_a = np.asarray(blk.current_a)[-1]
        if not self.limp.all() and self.now_s - self.heard_s > WATCHDOG_S:
            self.limp[:] = True  # the board's watchdog: torque off
            self.log("watchdog_trip", quiet_ms=round((self.now_s - self.heard_s) * 1e3, 1))

    def parse(self, arrived: float) -> None:  # each whole line, answered at the wire's pace
        while b"\n" in self.rx:
            line, _, rest = bytes(self.rx).partition(b"\n")
            self.rx[:] = rest
            end = self.receive(arrived, len(line) + 1)
            self.heard_s = self.now_s
            self.send(self.answer(line.decode(errors="replace").split()).encode() + b"\n", end)

    def answer(self, words: list[str]) -> str:
        if words == ["I"]:
            return f"ID textservo 1 watchdog_ms={WATCHDOG_S * 1000:g}"
        if words[:1] == ["E"] and len(words) == 2:
            self.limp[:] = words[1] != "1"
            self.log("torque_on" if words[1] == "1" else "torque_off")
            return "OK"
        if words[:1] == ["G"] and len(words) == 5:
            self.goal_rev = np.array([float(w) / 1000 for w in words[1:3]])
            self.speed_rev_s = np.array([float(w) / 1000 for w in words[3:5]])
        mA = np.round(self.current_a * 1000).astype(int)
        return "P " + " ".join(str(round(x * 1000)) for x in self.pos_rev) + f" {mA[0]} {mA[1]} 0"


BACKEND = servo.Backend(
    "textservo",
    "two servos behind a line-based text protocol (an example)",
    open_robot,
    parse_uri,
    make_emulator=TextServoEmulator,  # a plugin may name it "textservo:TextServoEmulator" instead
    uri_example="textservo:/dev/ttyACM0",
)
