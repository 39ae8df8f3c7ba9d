"""The plugin point: servo families found by URI kind through the `crawler.backends` entry points,
the two built-in ones declared that way, and a family from a separate package (installed here as
a distribution on sys.path) reached by its URI and run through a trial, without touching crawler."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from collections.abc import Iterator
from importlib.metadata import entry_points
from pathlib import Path

import pytest

from hal.errors import DeviceUriError
from hal.servo.registry import ENTRY_POINT_GROUP, Backend, backend_for, backend_kinds
from hal.uri import parse_device_uri


def test_the_built_in_families_are_declared_as_entry_points() -> None:
    declared = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    assert declared["dynamixel"] == "hal.dynamixel:BACKEND"
    assert declared["feetech"] == "hal.feetech:BACKEND"
    assert declared["odrive"] == "hal.odrive:BACKEND"
    for kind in ("dynamixel", "feetech", "odrive"):
        backend = backend_for(kind)
        assert isinstance(backend, Backend) and backend.kind == kind and backend.make_emulator is not None
        backend.parse_uri(backend.uri_example)  # the documented example is a valid URI


@pytest.fixture
def toy_package(tmp_path: Path) -> Iterator[Path]:
    """A separate package `toy_servos` with its own dist-info declaring a `toy` backend."""
    (tmp_path / "toy_servos.py").write_text(
        textwrap.dedent(
            '''
            """Two pretend servos: the sim crawler behind a URI kind of its own."""
            from hal.servo.registry import Backend
            from hal.errors import DeviceUriError
            from hal.robot import Spine
            from hal.sim_robot import SimRobot

            def parse_uri(text):
                if not text.startswith("toy:") or text.partition("?")[0] == "toy:":
                    raise DeviceUriError(f"device {text!r}: expected toy:NAME")
                return text[4:]

            def open_robot(text, limits=None, *, operator=None):
                from sim import CrawlerSim, SimParams
                parse_uri(text)
                def make(spine):
                    k = spine.stiffness_n_per_mm
                    return CrawlerSim(SimParams(), spine=spine.kind, stiffness_n_per_mm=k)

                return SimRobot(make, limits)

            BACKEND = Backend("toy", "the sim, renamed", open_robot, parse_uri, uri_example="toy:one")
            '''
        )
    )
    info = tmp_path / "toy_servos-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-servos\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\ntoy = toy_servos:BACKEND\n")
    sys.path.insert(0, str(tmp_path))
    try:
        yield tmp_path
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("toy_servos", None)


def test_a_family_from_another_package_is_found_by_its_uri_kind(toy_package: Path) -> None:
    assert "toy" in backend_kinds()
    assert parse_device_uri("toy:one").kind == "toy"
    with pytest.raises(DeviceUriError, match="expected toy:NAME"):
        parse_device_uri("toy:?")
    from crawler.wiring import open_robot
    from trials.spec import TrialSpec
    from trials.trial import run_trial

    with open_robot("toy:one") as robot:
        result = run_trial(robot, TrialSpec.from_dict({"spine": "rigid", "distance_mm": 100}))
    assert result.status == "completed"


def test_an_unknown_kind_lists_the_known_ones() -> None:
    with pytest.raises(DeviceUriError, match="expected sim, serial, can or dynamixel, feetech, odrive"):
        parse_device_uri("stepper:/dev/ttyUSB0")


def test_a_plugin_cannot_take_our_own_kinds(toy_package: Path) -> None:
    info = toy_package / "toy_servos-0.1.dist-info" / "entry_points.txt"
    info.write_text(f"[{ENTRY_POINT_GROUP}]\nserial = toy_servos:BACKEND\n")
    assert backend_for("serial") is None
    assert parse_device_uri("serial:/dev/null").kind == "serial"


def test_a_family_names_its_emulator_and_imports_it_only_when_one_is_asked_for() -> None:
    """Using a family (its declaration, its bus) never loads its emulator; asking for an emulator
    does, by the name the declaration gives."""
    code = (
        "import sys\n"
        "from hal.servo.registry import backend_for, _attr\n"
        "for kind in ('dynamixel', 'feetech', 'odrive'):\n"
        "    b = backend_for(kind)\n"
        "    b.parse_uri(b.uri_example)\n"
        "    assert isinstance(b.make_emulator, str), b.make_emulator\n"
        "    assert f'hal.{kind}.emulator' not in sys.modules, kind\n"
        "    cls = _attr(b.make_emulator)\n"
        "    assert cls.__module__ == f'hal.{kind}.emulator' and f'hal.{kind}.emulator' in sys.modules\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


def test_the_plugin_paths_before_the_move_still_import_with_a_warning() -> None:
    """A family written against `hal.backends` (the layout before hal had a folder per family) keeps
    working: the same objects, and a DeprecationWarning that names the new homes."""
    code = (
        "import warnings\n"
        "warnings.simplefilter('error', DeprecationWarning)\n"
        "try:\n"
        "    import hal.backends\n"
        "except DeprecationWarning as w:\n"
        "    print(w)\n"
        "warnings.simplefilter('ignore', DeprecationWarning)\n"
        "import hal.backends, hal.backends.registry, hal.backends.servo_robot, hal.backends.emulation\n"
        "import hal.servo.registry, hal.servo.bus, hal.servo.robot, hal.servo.emulator\n"
        "assert hal.backends.Backend is hal.servo.registry.Backend\n"
        "assert hal.backends.registry.backend_for is hal.servo.registry.backend_for\n"
        "assert hal.backends.servo_robot.ServoBus is hal.servo.bus.ServoBus\n"
        "assert hal.backends.servo_robot.ServoRobot is hal.servo.robot.ServoRobot\n"
        "assert hal.backends.emulation.ServoEmulator is hal.servo.emulator.ServoEmulator\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    warning, ok = done.stdout.strip().splitlines()
    assert "hal.backends is deprecated" in warning and "hal.servo.registry" in warning and ok == "ok"
