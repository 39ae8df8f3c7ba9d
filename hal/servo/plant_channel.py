"""The emulators' virtual-only channel to their plant, beside the servo bus: real servos have no
odometry and cannot swap a spring, so an emulator offers what the operator and a tape measure do
on a bench. JSON lines over TCP on 127.0.0.1, one host at a time:

    host → emulator   {"op": "reset", "seed": N, "stiffness_n_per_mm": K or null}   → {"ok": true}
                      {"op": "mark", "run": N}   a run starts now: distance and time from here
    emulator → host   {"r": N, "t": S, "d": M}   every 10 ms of device time after a mark: device
                                          seconds and metres since mark N

The emulator's device URI names it (`plant=127.0.0.1:PORT`); nothing else in the host uses it.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from typing import Any

import numpy as np

from hal.device_io import OneClientServer
from hal.errors import DeviceUriError, LinkError
from hal.servo.bus import FloatArray, PlantLink

__all__ = ["PlantChannelClient", "PlantChannelServer"]

DISTANCE_PERIOD_S = 0.01


class PlantChannelServer:
    """The emulator's end: `poll()` in its loop returns the requests that arrived; `send_distance`
    streams the distance after a mark."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.tcp = OneClientServer(host, port)
        self.address = self.tcp.address
        self._buf = b""
        self.marked_at_s: float | None = None
        self.next_at_s = 0.0
        self.run = 0

    def describe(self) -> str:
        return f"{self.address[0]}:{self.address[1]}"

    def poll(self) -> list[dict[str, Any]]:
        what, data = self.tcp.poll(0.0)
        if what in ("accepted", "closed"):
            self._buf, self.marked_at_s = b"", None
        if what != "data":
            return []
        self._buf += data
        out = []
        while b"\n" in self._buf:
            line, self._buf = self._buf.split(b"\n", 1)
            try:
                req = json.loads(line)
            except ValueError:
                continue
            if isinstance(req, dict):
                out.append(req)
        return out

    def reply(self, doc: dict[str, Any]) -> None:
        self.tcp.send((json.dumps(doc) + "\n").encode())

    def mark(self, now_s: float, run: int) -> None:
        self.marked_at_s = now_s
        self.next_at_s = now_s
        self.run = run

    def send_distance(self, times_s: FloatArray, distance_m: FloatArray, origin_m: float) -> None:
        """After a mark: one line per 10 ms of device time within this block of plant steps."""
        if self.marked_at_s is None or not len(times_s):
            return
        lines = []
        for k in np.flatnonzero(times_s >= self.next_at_s - 1e-12):
            if times_s[k] < self.next_at_s - 1e-12:
                continue
            lines.append(
                json.dumps(
                    {
                        "r": self.run,
                        "t": round(float(times_s[k]) - self.marked_at_s, 6),
                        "d": float(distance_m[k]) - origin_m,
                    }
                )
            )
            self.next_at_s = float(times_s[k]) + DISTANCE_PERIOD_S
        if lines:
            self.tcp.send(("\n".join(lines) + "\n").encode())

    def close(self) -> None:
        self.tcp.close()


class PlantChannelClient(PlantLink):
    """The host's end, opened from the URI's `plant=HOST:PORT`."""

    def __init__(self, address: str) -> None:
        host, _, port = address.rpartition(":")
        if not port.isdigit():
            raise DeviceUriError(f"plant={address!r}: expected HOST:PORT")
        try:
            self.sock = socket.create_connection((host or "127.0.0.1", int(port)), timeout=5.0)
        except OSError as exc:
            raise LinkError(f"plant channel {address}: {exc}") from exc
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(0.1)
        self._lock = threading.Lock()
        self._t: list[float] = []
        self._d: list[float] = []
        self._acks = 0
        self._run = 0
        self._closing = threading.Event()
        self._reader = threading.Thread(target=self._read, name="plant-channel", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        buf = b""
        while not self._closing.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buf += data
            *lines, buf = buf.split(b"\n")
            with self._lock:
                for line in lines:
                    doc = json.loads(line)
                    if "ok" in doc:
                        self._acks += 1
                    elif doc.get("r") == self._run:  # not a late line of the run before
                        self._t.append(doc["t"])
                        self._d.append(doc["d"])

    def _send(self, doc: dict[str, Any]) -> None:
        try:
            self.sock.sendall((json.dumps(doc) + "\n").encode())
        except OSError as exc:
            raise LinkError(f"plant channel: {exc}") from exc

    def reset(self, seed: int, stiffness_n_per_mm: float | None) -> None:
        with self._lock:
            acks = self._acks
        self._send({"op": "reset", "seed": seed, "stiffness_n_per_mm": stiffness_n_per_mm})
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with self._lock:
                if self._acks > acks:
                    return
            time.sleep(0.002)
        raise LinkError("plant channel: the emulator did not confirm the reset within 5 s")

    def mark(self) -> None:
        with self._lock:
            self._run += 1
            self._t.clear()
            self._d.clear()
            run = self._run
        self._send({"op": "mark", "run": run})

    def distance_samples(self) -> tuple[FloatArray, FloatArray]:
        with self._lock:
            return np.array(self._t), np.array(self._d)

    def close(self) -> None:
        self._closing.set()
        self._reader.join(1.0)
        self.sock.close()
