"""The shared half of the servo emulators: a `Plant` stepped in real or scaled time, each servo
driving its slider toward a target (or limp), the plant channel (reset, mark, distance), and the
JSON-lines event log tests read. A family's emulator fills in the bus: `service()` reads and answers
its wire between plant blocks, `targets()` says where each servo drives, `after_block()` updates
what the servos report.

Device time is the plant's clock (tick × dt), paced against wall time by the loop the virtual
firmware uses too (`hal.pacing.PacedDevice`: `speed` times faster than wall time). Wire times (what
a packet takes at the bus's bit rate) are wall time: the host on the other end is real.
"""

from __future__ import annotations

import errno
import math
import os
import select
import threading
import time
from abc import abstractmethod
from typing import IO, Any
from urllib.parse import parse_qsl

import numpy as np

from hal.device_io import Pty
from hal.errors import DeviceUriError
from hal.pacing import PacedDevice, PlantFactory, realtime_priority
from hal.plant import PlantBlock
from hal.servo.bus import FloatArray, refuse_blank
from hal.servo.plant_channel import PlantChannelServer

__all__ = ["PlantFactory", "SerialServoEmulator", "ServoEmulator", "parse_emulator_spec"]


def parse_emulator_spec(spec: str, where: str, known: set[str]) -> tuple[str, dict[str, str]]:
    """An emulator's `[LINK][?key=value&…]`: (LINK, options); DeviceUriError naming a bad query, a
    blank value or a key not in `known` (`where` begins each message: the flag as typed)."""
    link, _, query = spec.partition("?")
    try:
        opts = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
    except ValueError:
        raise DeviceUriError(f"{where} {spec!r}: bad options {query!r}") from None
    refuse_blank(opts, f"{where} {spec!r}")
    if set(opts) - known:
        raise DeviceUriError(
            f"{where} {spec!r}: unknown option(s) {sorted(set(opts) - known)}; known: {sorted(known)}"
        )
    return link, opts


class ServoEmulator(PacedDevice):
    """Run with `run(stop_event)`, or `start()` / `stop()` on a thread of its own."""

    thread_name = "servo-emulator"
    poll_s = 0.002

    def __init__(
        self,
        make_plant: PlantFactory,
        *,
        n_servos: int = 2,
        speed: float = 1.0,
        events: IO[str] | None = None,
    ) -> None:
        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError(
                f"a servo emulator runs in real or scaled time: speed must be finite, not {speed}"
            )
        super().__init__(make_plant, speed=speed, events=events)
        self.n_servos = n_servos
        self.limp = np.ones(n_servos, dtype=bool)  # torque off: the slider goes where it is pushed
        self.setpoint_m = self.plant.state().position_m.copy()
        self.channel = PlantChannelServer()
        self.origin_m = self.plant.state().distance_m
        self._next_plant: tuple[threading.Thread, dict[str, Any], float | None, int] | None = None

    # ------------------------------------------------------------------ the family's part
    # (and `service(timeout_s)`: read and answer the bus, from hal.pacing.PacedDevice)
    @abstractmethod
    def targets(self) -> tuple[FloatArray, FloatArray]:
        """Per servo: where it drives its slider (m) and its speed cap (m/s, inf for none). Servos
        marked in `self.limp` are not driven."""

    @abstractmethod
    def after_block(self, blk: PlantBlock) -> None:
        """Update what the servos report from the plant; check their watchdogs."""

    def on_reset(self) -> None:
        """The plant was placed anew: hold where the sliders now are."""

    @abstractmethod
    def describe(self) -> str:
        """The device URI the host should use."""

    def close(self) -> None:
        self.channel.close()

    # ------------------------------------------------------------------ running (hal.pacing)
    def on_boot(self) -> dict[str, Any]:
        self.realtime = realtime_priority()  # a servo keeps its own time whatever else runs
        return {"speed": self.speed, "realtime": self.realtime}

    def block(self, n: int) -> bool:
        self._plant_requests()
        self._step(n)
        return False

    def _plant_requests(self) -> None:
        if self._next_plant is not None and not self._next_plant[0].is_alive():
            self._swap_plant()
        for req in self.channel.poll():
            if req.get("op") == "reset":
                self._build_plant(req.get("stiffness_n_per_mm") or None, int(req.get("seed", 0)))
            elif req.get("op") == "mark":
                self.origin_m = self.plant.state().distance_m
                self.channel.mark(self.now_s, int(req.get("run", 0)))
                self.log("mark", run=req.get("run"))

    def _build_plant(self, stiffness: float | None, seed: int) -> None:
        """A new plant is built on a thread of its own (a pymunk crawler takes ~0.25 s to make): the
        servos go on answering the bus and stepping the old plant meanwhile, as a real servo answers
        whatever its slider does, and the new one takes over at the next block once it is ready."""
        made: dict[str, Any] = {}

        def build() -> None:
            try:
                plant = self.make_plant(stiffness)
                plant.reset(seed)
                made["plant"] = plant
            except Exception as exc:  # reported to the host through the channel's reply
                made["error"] = f"{type(exc).__name__}: {exc}"

        thread = threading.Thread(target=build, name="plant-reset", daemon=True)
        thread.start()
        self._next_plant = (thread, made, stiffness, seed)

    def _swap_plant(self) -> None:
        assert self._next_plant is not None
        _, made, stiffness, seed = self._next_plant
        self._next_plant = None
        if "plant" not in made:
            self.channel.reply({"ok": False, "error": made.get("error", "the plant was not made")})
            return
        self.plant = made["plant"]
        self.setpoint_m = self.plant.state().position_m.copy()
        self.origin_m = self.plant.state().distance_m
        self.on_reset()
        self.log("reset_plant", seed=seed, stiffness_n_per_mm=stiffness)
        self.channel.reply({"ok": True})

    def command(self, n: int) -> FloatArray:
        """The plant's setpoints for the next `n` steps, shape (n, servos): each servo moves its
        setpoint toward its target no faster than its speed cap (a velocity profile); a limp one
        follows its slider."""
        target, vmax = self.targets()
        here = self.plant.state().position_m
        start = np.where(self.limp, here, self.setpoint_m)
        reach = np.where(np.isfinite(vmax), vmax * n * self.dt, np.inf)
        end = np.where(self.limp, here, start + np.clip(target - start, -reach, reach))
        frac = np.arange(1, n + 1)[:, None] / n
        if np.isfinite(reach).any():
            return np.asarray(start + (end - start) * frac)
        return np.asarray(np.broadcast_to(end, (n, self.n_servos)))

    def _step(self, n: int) -> None:
        command = self.command(n)
        blk = self.plant.step_block(np.ascontiguousarray(command, dtype=float))
        self.setpoint_m = np.array(command[-1], dtype=float)
        self.tick += n
        times = np.asarray((self.tick - n + np.arange(1, n + 1)) * self.dt, dtype=np.float64)
        self.channel.send_distance(times, np.asarray(blk.distance_m), self.origin_m)
        self.after_block(blk)


class SerialServoEmulator(ServoEmulator):
    """A servo bus on a pseudo-terminal, with the wire's timing: what every serial family's
    emulator shares. The family fills in `baudrate`, `parse(arrived)` (take whole packets from
    `self.rx`, act on them, answer with `send`) and the `ServoEmulator` part.

    An instruction's last byte reaches the servos `wire_s(len)` after the later of when it arrived
    and when the bus was last free (`receive`); an answer leaves after a servo's return delay once
    the bus is free and reaches the host when its own last byte would (`send`). The bytes go out
    in that order from `service`, at those times (wall time: the host on the other end is real)."""

    def __init__(
        self,
        make_plant: PlantFactory,
        *,
        link: str | None,
        n_servos: int = 2,
        speed: float = 1.0,
        events: IO[str] | None = None,
    ) -> None:
        super().__init__(make_plant, n_servos=n_servos, speed=speed, events=events)
        self.port = Pty(link or None)  # we speak the family's protocol on its master
        self.fd = self.port.master
        self.rx = bytearray()
        self._out: list[tuple[float, bytes]] = []  # (wall time the last byte arrives, bytes)
        self._bus_free = 0.0

    @property
    @abstractmethod
    def baudrate(self) -> int: ...

    @abstractmethod
    def parse(self, arrived: float) -> None:
        """Act on the whole packets in `self.rx` (received at wall time `arrived`); keep the rest."""

    def device_uri(self, kind: str, *options: str) -> str:
        """The URI the host uses: `kind:` the pty (or its link), the family's `options`, then the
        plant channel and, in scaled time, the speed, which every emulator's URI must carry."""
        parts = [*options, f"plant={self.channel.describe()}"]
        if self.speed != 1.0:
            parts.append(f"speed={self.speed:g}")
        return f"{kind}:{self.port.link or self.port.slave_name}?{'&'.join(parts)}"

    def wire_s(self, n_bytes: int) -> float:
        """8N1: ten bits a byte."""
        return n_bytes * 10 / self.baudrate

    def receive(self, arrived: float, n_bytes: int) -> float:
        """When an instruction of `n_bytes` that arrived at `arrived` has reached the servos."""
        end = max(arrived, self._bus_free) + self.wire_s(n_bytes)
        self._bus_free = end
        return end

    def send(self, packet: bytes, end: float, delay_s: float = 0.0) -> float:
        """Queue an answer to an instruction that ended at `end`, after `delay_s` (a servo's return
        delay); returns when its last byte reaches the host."""
        done = max(end, self._bus_free) + delay_s + self.wire_s(len(packet))
        self._bus_free = done
        self._out.append((done, packet))
        self._out.sort(key=lambda item: item[0])
        return done

    def service(self, timeout_s: float) -> None:
        self._flush()
        wait = timeout_s
        if self._out:
            wait = max(0.0, min(wait, self._out[0][0] - time.monotonic()))
        r, _, _ = select.select([self.fd], [], [], wait)
        if r:
            try:
                data = os.read(self.fd, 65536)
            except (BlockingIOError, InterruptedError):
                data = b""
            except OSError as exc:
                if exc.errno != errno.EIO:
                    raise
                data = b""
            if data:
                self.rx += data
                self.parse(time.monotonic())
        self._flush()

    def _flush(self) -> None:
        now = time.monotonic()
        while self._out and self._out[0][0] <= now:
            _, data = self._out.pop(0)
            try:
                os.write(self.fd, data)
            except BlockingIOError:
                pass  # nobody reads: the bytes are lost, as on a wire
            except OSError as exc:
                if exc.errno != errno.EIO:
                    raise

    def close(self) -> None:
        super().close()
        self.port.close()
