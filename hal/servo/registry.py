"""Servo families by URI kind, the way python-can finds its interfaces: a table of the built-in
ones plus Python entry points in the group `crawler.backends`, each imported only when its kind is
used. A separate package adds a family by declaring, in its pyproject.toml,

    [project.entry-points."crawler.backends"]
    mykind = "my_package.crawler_backend:BACKEND"

where BACKEND is a `Backend`; then `--device mykind:…` reaches it (and `crawler emulate` can run
its emulator, if it has one). The built-in families are declared the same way, in their
folders' `__init__` (`hal.dynamixel`, `hal.feetech`, `hal.odrive`), naming their emulators as "module:attr" so
that importing a family does not import its emulator.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import IO, Any

from hal.errors import DeviceUriError

__all__ = ["BUILTIN", "ENTRY_POINT_GROUP", "Backend", "backend_for", "backend_kinds"]

ENTRY_POINT_GROUP = "crawler.backends"
BUILTIN = {
    "dynamixel": "hal.dynamixel:BACKEND",
    "feetech": "hal.feetech:BACKEND",
    "odrive": "hal.odrive:BACKEND",
}
RESERVED = ("sim", "serial", "can")  # our own kinds: a plugin cannot take them


@dataclass(frozen=True, slots=True)
class Backend:
    """One servo family.

    open_robot(uri_text, limits, *, operator) -> hal.robot.Robot   connected, configured, still
    parse_uri(uri_text) -> Any                                     check a URI (DeviceUriError)
    make_emulator(spec, make_plant, *, speed, events) -> emulator  optional: has describe(),
        run(stop_event) and close(); make_plant(stiffness_n_per_mm | None) -> hal.plant.Plant.
        A callable, or its name as "module:attr", imported only when an emulator is asked for.
    """

    kind: str
    summary: str
    open_robot: Callable[..., Any]
    parse_uri: Callable[[str], Any]
    make_emulator: Callable[..., Any] | str | None = None
    uri_example: str = ""


def _attr(target: str) -> Any:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def _load(target: str) -> Backend:
    obj = _attr(target)
    if not isinstance(obj, Backend):
        raise DeviceUriError(f"{target}: not a hal.servo.registry.Backend")
    return obj


def _declared() -> dict[str, str]:
    """kind → 'module:attr', from the entry points, the built-ins filling any gap."""
    found = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name not in RESERVED}
    return {**BUILTIN, **found}


def backend_kinds() -> list[str]:
    return sorted(_declared())


def backend_for(kind: str) -> Backend | None:
    """The backend of a URI kind, imported now; None if no family declares it."""
    target = _declared().get(kind)
    return None if target is None else _load(target)


def emulator_for(
    kind: str, spec: str, make_plant: Callable[..., Any], *, speed: float, events: IO[str] | None
) -> Any:
    backend = backend_for(kind)
    if backend is None or backend.make_emulator is None:
        raise DeviceUriError(f"no emulator for {kind!r} devices")
    make = backend.make_emulator
    if isinstance(make, str):
        make = _attr(make)
    return make(spec, make_plant, speed=speed, events=events)
