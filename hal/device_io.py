"""The device end of a link, raw: what every emulated device (the virtual firmware, each servo
family's emulator, the plant channel) opens for a host to reach it, before any protocol. A
pseudo-terminal (`Pty`), a TCP server for one client at a time (`OneClientServer`), and a
socketcand rawmode server carrying raw CAN frames (`SocketcandServer`). Every server binds the
address it is given; the callers give 127.0.0.1 unless a user asks otherwise, and a server bound
to anything but loopback says so on stderr, naming the address (`warn_if_exposed`).
"""

from __future__ import annotations

import ipaddress
import os
import select
import socket
import sys
import time
import tty

from firmware_protocol import CanFrame
from hal.errors import DeviceUriError

__all__ = ["OneClientServer", "Pty", "SocketcandServer", "warn_if_exposed"]


def warn_if_exposed(host: str, port: int) -> bool:
    """Say on stderr when a server listens beyond this computer (not loopback): whoever can reach
    the address can drive the emulated robot. True when it warned."""
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to any interface
        loopback = False
    if loopback:
        return False
    where = "every network interface" if host in ("0.0.0.0", "::", "") else "a network interface"
    print(
        f"crawler: warning: listening on {host}:{port}, {where}: anyone who can reach this computer "
        "can connect and drive it (127.0.0.1 keeps it to this computer)",
        file=sys.stderr,
        flush=True,
    )
    return True


class Pty:
    """A pseudo-terminal: the host opens the slave (`/dev/pts/N`), the device keeps the master
    (non-blocking). With `link`, LINK is also made a symlink to the slave."""

    def __init__(self, link: str | None = None) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.slave_name = os.ttyname(slave)
        # Keep a slave fd open ourselves, so the master never sees a hang-up between host sessions.
        self.slave_keepalive = slave
        os.set_blocking(self.master, False)
        self.link = link
        if link:
            if os.path.lexists(link):
                # Only ever replace a link of our own (a symlink to a pty), never a user's file.
                target = os.readlink(link) if os.path.islink(link) else ""
                problem = None
                if not target.startswith("/dev/pts/"):
                    problem = "exists and is not a link to a pseudo-terminal; choose another name"
                elif os.path.exists(target):  # its pty is alive: another emulator serves this link
                    problem = (
                        f"is the link of a running emulator ({target}); stop it first, or choose another name"
                    )
                if problem:
                    os.close(self.master)
                    os.close(slave)
                    raise DeviceUriError(f"--serial {link}: {problem} (nothing was changed)")
                os.unlink(link)  # a link left by an emulator that is gone (its pty with it)
            os.symlink(self.slave_name, link)

    def close(self) -> None:
        for fd in (self.master, self.slave_keepalive):
            try:
                os.close(fd)
            except OSError:
                pass
        # Only our own link: another emulator may have made LINK its own since (after ours was gone).
        if self.link and os.path.islink(self.link) and os.readlink(self.link) == self.slave_name:
            os.unlink(self.link)


class OneClientServer:
    """A TCP server on one address serving one client at a time (a new connection replaces the old
    one). A client that stops reading is dropped after 0.5 s, so it never blocks the firmware."""

    def __init__(self, host: str, port: int) -> None:
        self.server = socket.create_server((host, port))
        self.server.setblocking(False)
        self.address: tuple[str, int] = self.server.getsockname()[:2]
        warn_if_exposed(host, self.address[1])
        self.client: socket.socket | None = None

    def poll(self, timeout_s: float) -> tuple[str, bytes]:
        """What happened within `timeout_s`: ("accepted", b""), ("data", bytes), ("closed", b"")
        or ("", b"") for nothing."""
        socks = [self.server] + ([self.client] if self.client else [])
        r, _, _ = select.select(socks, [], [], max(0.0, timeout_s))
        if self.server in r:
            conn, _ = self.server.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(0.5)
            self.drop()
            self.client = conn
            return "accepted", b""
        if self.client is None or self.client not in r:
            return "", b""
        try:
            data = self.client.recv(65536)
        except OSError:
            data = b""
        if not data:
            self.drop()
            return "closed", b""
        return "data", data

    def send(self, data: bytes) -> bool:
        """Send to the client; False (and the client dropped) if there is none or it failed."""
        if self.client is None:
            return False
        try:
            self.client.sendall(data)
            return True
        except OSError:
            self.drop()
            return False

    def drop(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None

    def close(self) -> None:
        self.drop()
        self.server.close()


class SocketcandServer:
    """A socketcand rawmode server: a CAN bus across processes for python-can's `socketcand`
    client, raw frames in and out (classic frames; one client at a time)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, channel: str = "vcan0") -> None:
        self.tcp = OneClientServer(host, port)
        self.address = self.tcp.address
        self.channel = channel
        self._buf = ""
        self._phase = "closed"  # closed → hello → open → raw
        self._hold_until = 0.0
        self._bad = 0  # commands that made no sense since the last take_bad()

    def take_bad(self) -> int:
        """How many bad commands arrived since the last call."""
        n, self._bad = self._bad, 0
        return n

    def _send_text(self, text: str) -> None:
        if not self.tcp.send(text.encode("ascii")):
            self._buf, self._phase = "", "closed"

    def send(self, frames: list[CanFrame]) -> None:
        # The client reads "< ok >" with a bare recv(): frames must not share that read, so hold
        # them briefly after the handshake (they are lost, as on a bus nobody listened to yet).
        if self._phase != "raw" or time.monotonic() < self._hold_until:
            return
        ts = time.time()
        self._send_text(
            "".join(f"< frame {f.arbitration_id:03X} {ts:.6f} {f.data.hex().upper()} >" for f in frames)
        )

    def receive(self, timeout_s: float) -> list[CanFrame]:
        """The frames the client sent within `timeout_s`."""
        what, data = self.tcp.poll(timeout_s)
        if what == "accepted":
            self._buf, self._phase = "", "hello"
            self._send_text("< hi >")
        elif what == "closed":
            self._buf, self._phase = "", "closed"
        if what != "data":
            return []
        self._buf += data.decode("ascii", "replace")
        out: list[CanFrame] = []
        while True:
            start, end = self._buf.find("<"), self._buf.find(">")
            if start < 0 or end < 0:
                self._buf = self._buf[-200:] if start < 0 else self._buf[start:]
                break
            command, self._buf = self._buf[start + 1 : end].split(), self._buf[end + 1 :]
            out += self._command(command)
        return out

    def _command(self, words: list[str]) -> list[CanFrame]:
        if not words:
            return []
        if words[0] == "open" and self._phase == "hello":
            self._phase = "open"
            self._send_text("< ok >")
        elif words[0] == "rawmode" and self._phase == "open":
            self._phase = "raw"
            self._hold_until = time.monotonic() + 0.2
            self._send_text("< ok >")
        elif words[0] == "send" and self._phase == "raw" and len(words) >= 3:
            try:
                ident, length = int(words[1], 16), int(words[2], 16)
                data = bytes(int(b, 16) for b in words[3 : 3 + length])
            except ValueError:
                self._bad += 1
                return []
            self._hold_until = 0.0  # the client is reading frames now
            return [CanFrame(ident, data, is_extended_id=len(words[1]) > 3)]
        else:
            self._bad += 1
        return []

    def close(self) -> None:
        self.tcp.close()
