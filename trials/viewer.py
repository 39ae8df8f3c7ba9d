"""`crawler view`: open recordings in the rerun viewer that ships in the rerun-sdk wheel, each with
the layout it carries (or, for files made before layouts went into them, `default_blueprint`).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from rerun.chunk import RrdReader

from trials.layout import default_blueprint
from trials.overview import CAMPAIGN_RRD

__all__ = ["VIEWER_OPTIONS", "RecordingError", "rrd_files", "view", "viewer_binary"]


class RecordingError(RuntimeError):
    """A recording that cannot be shown: a path that is not there or not an .rrd file."""


def rrd_files(paths: Sequence[Path]) -> list[Path]:
    """The .rrd files named, folders searched recursively (each sorted, a campaign's overview last:
    the viewer shows the last it loads); RecordingError for a path that does not exist or a file
    that is not .rrd."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.rglob("*.rrd"))
            out += sorted(found, key=lambda f: f.name == CAMPAIGN_RRD)
        elif p.is_file() and p.suffix == ".rrd":
            out.append(p)
        elif p.exists():
            raise RecordingError(f"{p}: not an .rrd file")
        else:
            raise RecordingError(f"{p}: no such file or folder")
    return out


def viewer_binary() -> str | None:
    """The rerun viewer that ships in the rerun-sdk wheel (RERUN_CLI_PATH overrides it, as rerun's
    own launcher allows), else one on PATH."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        folder = Path(spec.origin).parent
        exe = ".exe" if sys.platform.startswith("win") else ""
        for candidate in (folder / "Rerun.app" / "Contents" / "MacOS" / "Rerun", folder / f"rerun{exe}"):
            if candidate.is_file():
                return str(candidate)
    return shutil.which("rerun")


def _has_display() -> bool:
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _blueprint_files(files: list[Path], folder: Path) -> list[Path]:
    """For recordings made before the layout went into each file: one .rbl of `default_blueprint`
    per application id that no file given brings a blueprint for."""
    have: set[str] = set()
    need: set[str] = set()
    for f in files:
        try:
            reader = RrdReader(f)
            have.update(b.application_id for b in reader.blueprints())
            need.update(r.application_id for r in reader.recordings())
        except Exception:  # an unreadable file: the viewer will say what is wrong with it
            continue
    out = []
    for i, app_id in enumerate(sorted(need - have)):
        rbl = folder / f"layout-{i}.rbl"
        default_blueprint().save(app_id, rbl)
        out.append(rbl)
    return out


VIEWER_OPTIONS = (
    # The viewer also serves gRPC for SDKs to connect to: keep that on this machine.
    "--bind",
    "127.0.0.1",
    # A viewer of its own, even where something (another viewer, a test's receiver) holds the
    # default port: a second `rerun` would hand the files to that and exit.
    "--port",
    "auto",
)


def view(paths: Sequence[Path | str]) -> int:
    """`crawler view PATH...`: open the .rrd files (for a folder, every .rrd under it) in the rerun
    viewer, each with the layout it carries, and wait for the viewer to close. Returns its exit
    code; 2, with a one-line message on stderr, for paths that hold no recording; 1 where no viewer
    can open (no display, no viewer binary); 130 on Ctrl-C."""
    try:
        files = rrd_files([Path(p) for p in paths])
    except RecordingError as exc:
        print(f"crawler view: {exc}", file=sys.stderr)
        return 2
    if not files:
        print(f"crawler view: no .rrd files in {', '.join(map(str, paths))}", file=sys.stderr)
        return 2
    if not _has_display():
        print(
            "crawler view: no display here (neither DISPLAY nor WAYLAND_DISPLAY is set), so the rerun "
            f"viewer cannot open. Copy the {len(files)} .rrd file(s) to a machine with a display and run "
            "`crawler view` (or `rerun FILE...`) there.",
            file=sys.stderr,
        )
        return 1
    exe = viewer_binary()
    if exe is None:
        print("crawler view: the rerun viewer was not found (it comes with rerun-sdk)", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory(prefix="crawler-view-") as tmp:
        layouts = _blueprint_files(files, Path(tmp))
        argv = [exe, *VIEWER_OPTIONS, *map(str, files), *map(str, layouts)]
        try:
            return subprocess.call(argv)
        except KeyboardInterrupt:
            return 130
        except OSError as exc:
            print(f"crawler view: cannot start {exe}: {exc}", file=sys.stderr)
            return 1
