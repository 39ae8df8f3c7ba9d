"""A CAN bus opened for a host (`hal.can_bus.open_can_bus`), judged at the far end of a real
socketcand connection on 127.0.0.1: what reaches the server, and when."""

from __future__ import annotations

import threading
import time

import can
import numpy as np

from hal.can_bus import open_can_bus
from hal.device_io import SocketcandServer

BURSTS = 300  # at 5 ms: without TCP_NODELAY 1-2 % of bursts had a frame held ~40 ms (a delayed ACK)


def test_the_frames_of_one_period_reach_a_socketcand_server_together() -> None:
    """A host sends its period's frames back to back (the ODrive family: four, two per axis). Over
    socketcand each is a TCP write; with Nagle's algorithm on, a write waits while an earlier one
    is unacknowledged, and the server's delayed ACK held the rest of a burst 40-45 ms in 1-2 % of
    bursts (through the ODrive emulator the second axis took its goals 1-6 ms late on average, the
    measured phase 172.6-179.5° for 180°). The bus as opened must not ask for that."""
    server = SocketcandServer()
    host, port = server.address
    arrived: list[tuple[float, int]] = []
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            arrived.extend((time.perf_counter(), f.arbitration_id) for f in server.receive(0.002))

    thread = threading.Thread(target=serve, name="socketcand-server")
    thread.start()
    bus = None
    try:
        bus = open_can_bus(
            {"interface": "socketcand", "host": host, "port": port, "channel": "vcan0"}, "test"
        )
        time.sleep(0.3)  # the server drops frames for 0.2 s after the handshake (see SocketcandServer)
        for k in range(BURSTS):
            for ident in range(4):
                bus.send(can.Message(arbitration_id=ident, data=bytes([k % 256]), is_extended_id=False))
            time.sleep(0.005)
        deadline = time.monotonic() + 2.0
        while len(arrived) < 4 * BURSTS and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        stop.set()
        thread.join()
        if bus is not None:
            bus.shutdown()
        server.close()
    got = np.array(arrived)
    assert len(got) == 4 * BURSTS, f"{len(got)} of {4 * BURSTS} frames arrived"
    first, last = got[got[:, 1] == 0, 0], got[got[:, 1] == 3, 0]
    spread_ms = (last - first) * 1e3
    # 0.2-0.3 ms at most on a quiet host; a held frame is ~40 ms late
    assert np.max(spread_ms) < 20.0, (
        f"{int(np.sum(spread_ms >= 20.0))} bursts held, the worst {np.max(spread_ms):.1f} ms"
    )
