"""Rerun recordings of real sim trials, read back from the .rrd files with rerun's own reader.

No mocks of rerun: every test records with the real SDK and reads with `rerun.chunk.RrdReader`; the
live test streams to the viewer binary from the wheel, run headless as `--test-receive`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from crawler.wiring import open_robot
from trials.layout import CURSOR_CYCLES_AFTER, CURSOR_CYCLES_BEFORE, TIMELINE, Geometry, default_blueprint
from trials.overview import (
    CAMPAIGN_APPLICATION_ID,
    CAMPAIGN_PATHS,
    CAMPAIGN_RRD,
    _slug,
    record_campaign_overview,
)
from trials.recording import (
    DEFAULT_MAX_RATE_HZ,
    ENTITY_PATHS,
    SLOW_RATE_HZ,
    case_application_id,
    read_series,
    record_trial,
)
from trials.spec import TrialSpec
from trials.store import ResultsStore
from trials.trial import TrialResult, run_trial
from trials.viewer import VIEWER_OPTIONS, rrd_files, view, viewer_binary

SHORT_MM = 800.0  # a third of the course: every figure is there, in a third of the time


def _run(spec: TrialSpec) -> TrialResult:
    with open_robot("sim") as robot:
        return run_trial(robot, spec)


@pytest.fixture(scope="module")
def spring() -> TrialResult:
    return _run(TrialSpec(spine="spring", stiffness_n_per_mm=7.54, seed=1, distance_mm=SHORT_MM))


@pytest.fixture(scope="module")
def rigid() -> TrialResult:
    return _run(TrialSpec(spine="rigid", seed=2, distance_mm=SHORT_MM))


@dataclasses.dataclass
class Entity:
    """One entity read back: its static components, and its temporal rows in time order."""

    static: dict[str, Any]
    time_s: np.ndarray
    columns: dict[str, list[Any]]

    def __len__(self) -> int:
        return len(self.time_s)


def read(path: Path) -> dict[str, Entity]:
    """Every entity of the file's (only) recording, keyed by path without the leading slash."""
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    static: dict[str, dict[str, Any]] = {}
    temporal: dict[str, list[Any]] = {}
    for chunk in reader.stream():
        name = chunk.entity_path.lstrip("/")
        batch = chunk.to_record_batch()
        if chunk.is_static:
            row = {f.name: batch.column(i)[0].as_py() for i, f in enumerate(batch.schema) if ":" in f.name}
            static.setdefault(name, {}).update(row)
        else:
            temporal.setdefault(name, []).append(batch)
    out = {}
    for name in sorted(set(static) | set(temporal)):
        batches = temporal.get(name, [])
        times = [b.column("trial_time").to_numpy().astype("int64") for b in batches]
        t_ns = np.concatenate(times) if times else np.zeros(0, dtype=np.int64)
        cols: dict[str, list[Any]] = {}
        for b in batches:
            for i, f in enumerate(b.schema):
                if ":" in f.name:
                    cols.setdefault(f.name, []).extend(b.column(i).to_pylist())
        order = np.argsort(t_ns, kind="stable")
        out[name] = Entity(
            static.get(name, {}), t_ns[order] * 1e-9, {k: [v[j] for j in order] for k, v in cols.items()}
        )
    return out


def scalars(entity: Entity) -> np.ndarray:
    return np.array(entity.columns["Scalars:scalars"], dtype=np.float64)


# ------------------------------------------------------------------------------------ contents


def test_streaming_live_still_writes_the_whole_file(live_stream: LiveStream) -> None:
    # First in the module, so that the receiver's idle wait (see live_stream) overlaps the rest.
    path = live_stream.path
    assert path is not None and set(read(path)) - {"__properties"} == set(ENTITY_PATHS)


def test_every_entity_path_is_recorded_and_documented(spring: TrialResult, tmp_path: Path) -> None:
    path = record_trial(spring, tmp_path / "t.rrd")
    assert path == tmp_path / "t.rrd"
    entities = read(path)
    assert set(entities) - {"__properties"} == set(ENTITY_PATHS)
    assert all(doc.strip() for doc in ENTITY_PATHS.values())
    assert entities["__properties"].static["RecordingInfo:name"] == [
        "spring 7.54 N/mm · rep 0 · seed 1 · completed"
    ]


def test_every_sample_when_asked_matches_the_telemetry(spring: TrialResult, tmp_path: Path) -> None:
    tel = spring.telemetry
    entities = read(record_trial(spring, tmp_path / "t.rrd", max_rate_hz=None) or Path())
    for name in ("position_mm", "distance_mm", "speed_mm_s", "current_a", "slip_mm", "deflection_mm"):
        e = entities[name]
        assert len(e) == len(tel), name
        np.testing.assert_allclose(e.time_s, tel.time_s, rtol=0, atol=1e-9)
    pos = scalars(entities["position_mm"])
    assert pos.shape == (len(tel), 4)
    for col, want in enumerate(
        (tel.command_m[:, 0], tel.position_m[:, 0], tel.command_m[:, 1], tel.position_m[:, 1])
    ):
        np.testing.assert_allclose(pos[:, col] * 1e-3, want, rtol=1e-12, atol=1e-15)
    # to float32 precision at least, as the brief asks; in fact float64 throughout
    np.testing.assert_array_equal(
        (pos[:, 1] * 1e-3).astype(np.float32), tel.position_m[:, 0].astype(np.float32)
    )
    np.testing.assert_allclose(scalars(entities["current_a"]), tel.current_a, rtol=1e-12)
    np.testing.assert_allclose(scalars(entities["distance_mm"])[:, 0], tel.distance_m * 1e3, rtol=1e-12)
    slip, deflection = scalars(entities["slip_mm"]), scalars(entities["deflection_mm"])
    np.testing.assert_allclose(slip, tel.foot_slip_m * 1e3, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(deflection[:, 0], tel.spring_deflection_m * 1e3, rtol=1e-12, atol=1e-12)
    names = entities["position_mm"].static["SeriesLines:names"]
    assert names == ["rear commanded", "rear measured", "front commanded", "front measured"]


def test_speed_is_the_smoothed_rate_of_the_distance(spring: TrialResult, tmp_path: Path) -> None:
    tel = spring.telemetry
    e = read(record_trial(spring, tmp_path / "t.rrd", max_rate_hz=None) or Path())["speed_mm_s"]
    speed = scalars(e)[:, 0]
    assert np.isfinite(speed).all()
    # Integrated over the steady part, the speed gives back the distance covered there.
    steady = (tel.time_s > 2.0) & (tel.time_s < tel.time_s[-1] - 1.0)
    t, v = tel.time_s[steady], speed[steady]
    covered_mm = (tel.distance_m[steady][-1] - tel.distance_m[steady][0]) * 1e3
    assert np.sum((v[1:] + v[:-1]) / 2 * np.diff(t)) == pytest.approx(covered_mm, rel=0.02)
    # Averaged over a drive period, it has none of the stroke's ripple left.
    assert np.std(v) < 0.25 * np.mean(v)


def test_default_rates_keep_exact_samples(spring: TrialResult, tmp_path: Path) -> None:
    tel = spring.telemetry
    entities = read(record_trial(spring, tmp_path / "t.rrd") or Path())
    rate_hz = (len(tel) - 1) / (tel.time_s[-1] - tel.time_s[0])
    for name, cap in (("position_mm", DEFAULT_MAX_RATE_HZ), ("distance_mm", SLOW_RATE_HZ)):
        stride = math.ceil(rate_hz / cap - 1e-9)
        e = entities[name]
        assert len(e) == len(tel.time_s[::stride])
        assert len(e) / (tel.time_s[-1] - tel.time_s[0]) <= cap * 1.01
        np.testing.assert_allclose(e.time_s, tel.time_s[::stride], atol=1e-9)
    np.testing.assert_allclose(
        scalars(entities["position_mm"])[:, 1] * 1e-3, tel.position_m[::10, 0], rtol=1e-12
    )
    np.testing.assert_allclose(
        scalars(entities["distance_mm"])[:, 0] * 1e-3, tel.distance_m[::40], rtol=1e-12
    )


def test_scene_draws_the_robot_where_the_telemetry_puts_it(spring: TrialResult, tmp_path: Path) -> None:
    geo = Geometry()
    tel = spring.telemetry
    entities = read(record_trial(spring, tmp_path / "t.rrd", geometry=geo) or Path())
    robot, wheels = entities["scene/robot"], entities["scene/wheels"]
    frames = len(robot)
    assert frames == pytest.approx((tel.time_s[-1] - tel.time_s[0]) * geo.scene_rate_hz, abs=2)
    assert len(wheels) == frames
    idx = np.searchsorted(tel.time_s, robot.time_s - 1e-9)
    np.testing.assert_allclose(tel.time_s[idx], robot.time_s, atol=1e-9)
    strips = robot.columns["LineStrips2D:strips"]
    assert all(len(frame) == 6 for frame in strips)
    assert robot.static["LineStrips2D:labels"][:5] == [
        "rear body",
        "front body",
        "rear wedge",
        "front wedge",
        "spring",
    ]
    centre = np.array([[np.mean(np.array(f[k])[:4, 0]) for k in (0, 1)] for f in strips])  # boxes: 4 corners
    # Front minus rear body: the spacing plus the spine's deflection (float32 geometry, in mm).
    np.testing.assert_allclose(
        centre[:, 1] - centre[:, 0], geo.body_spacing_m * 1e3 + tel.spring_deflection_m[idx] * 1e3, atol=2e-3
    )
    # Each wedge's back face sits at its slider's position on its body (the vertical face at -w/2).
    for k, body in ((2, 0), (3, 1)):
        back_x = np.array([f[k][0][0] for f in strips])
        want = centre[:, body] + tel.position_m[idx, body] * 1e3 - geo.wedge_width_m * 1e3 / 2
        np.testing.assert_allclose(back_x, want, atol=2e-3)
    spine = strips[0][4]
    assert len(spine) > 2  # a zigzag
    # The frame follows the robot: its centre stays near x = 0 while it crawls SHORT_MM.
    assert np.abs(centre.mean(axis=1)).max() < 15.0
    w = np.array(wheels.columns["Points2D:positions"])
    assert w.shape == (frames, 4, 2)
    np.testing.assert_allclose(w[:, 1, 0] - w[:, 0, 0], geo.wheel_base_m * 1e3, atol=1e-3)
    assert wheels.static["Points2D:radii"] == [pytest.approx(geo.wheel_radius_m * 1e3)]


def test_rigid_spine_is_a_straight_bar(rigid: TrialResult, tmp_path: Path) -> None:
    entities = read(record_trial(rigid, tmp_path / "t.rrd") or Path())
    robot = entities["scene/robot"]
    assert all(len(frame[4]) == 2 for frame in robot.columns["LineStrips2D:strips"])
    assert robot.static["LineStrips2D:labels"][4] == "rigid spine"
    np.testing.assert_allclose(scalars(entities["deflection_mm"])[:, 0], 0.0)


def test_document_holds_the_result_and_spec(spring: TrialResult, tmp_path: Path) -> None:
    doc = read(record_trial(spring, tmp_path / "t.rrd") or Path())["trial"].static
    assert doc["TextDocument:media_type"] == ["text/markdown"]
    text = doc["TextDocument:text"][0]
    assert text.startswith("# spring 7.54 N/mm, repetition 0 (seed 1)")
    assert "**completed**" in text and "| stiffness_n_per_mm | 7.54 |" in text
    block = text.split("```json\n", 1)[1].rsplit("\n```", 1)[0]
    assert json.loads(block) == json.loads(json.dumps(spring.as_dict()))


def _device_like(result: TrialResult) -> TrialResult:
    """What a real robot reports: positions, commands, currents and distance, nothing else."""
    tel = result.telemetry
    n = len(tel)
    nan = np.full((n, 2), math.nan)
    return dataclasses.replace(
        result,
        telemetry=dataclasses.replace(
            tel, foot_slip_m=nan, spring_deflection_m=np.full(n, math.nan), body_x_m=nan.copy()
        ),
        device={"uri": "serial:/dev/ttyUSB0", "virtual": False},
    )


def test_a_device_without_geometry_records_no_scene(spring: TrialResult, tmp_path: Path) -> None:
    entities = read(record_trial(_device_like(spring), tmp_path / "t.rrd") or Path())
    assert not [name for name in entities if name.startswith("scene/")]
    assert not {"slip_mm", "deflection_mm"} & set(entities)  # not measured: left out, not a NaN line
    assert {"position_mm", "current_a", "distance_mm", "speed_mm_s", "trial"} <= set(entities)


def test_an_empty_trial_still_records_its_document(spring: TrialResult, tmp_path: Path) -> None:
    empty = dataclasses.replace(spring, status="fault", reason="LinkLost", telemetry=spring.telemetry.head(0))
    entities = read(record_trial(empty, tmp_path / "t.rrd") or Path())
    assert set(entities) - {"__properties"} == {"trial"}
    assert "**fault**: LinkLost" in entities["trial"].static["TextDocument:text"][0]


def test_nowhere_to_record_records_nothing(spring: TrialResult) -> None:
    assert record_trial(spring, None) is None


def test_blueprint_saves_as_a_blueprint_file(tmp_path: Path) -> None:
    default_blueprint().save("crawler", tmp_path / "layout.rbl")
    reader = RrdReader(tmp_path / "layout.rbl")
    assert [b.application_id for b in reader.blueprints()] == ["crawler"]


# ------------------------------------------------------------------------------------ live


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_listening(port: int, proc: subprocess.Popen[bytes], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the receiver exited early ({proc.returncode})")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    pytest.fail("the receiver never listened")


@dataclasses.dataclass
class LiveStream:
    """A trial streamed live to a headless receiver while its file was written."""

    receiver: subprocess.Popen[bytes]
    path: Path | None


@pytest.fixture(scope="module")
def live_stream(spring: TrialResult, tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveStream]:
    """`rerun --test-receive` on 127.0.0.1 (a headless viewer that exits 0 once it has ingested a
    stream), and the spring trial recorded to a file and streamed to it. The receiver cannot tell
    that a client has gone (rerun's RR-3373): it exits a dozen seconds after the last message. The
    module's other tests run meanwhile; the test that waits for its verdict comes last."""
    exe = viewer_binary()
    if exe is None:
        pytest.skip("no rerun viewer binary in this environment")
    try:
        subprocess.run([exe, "--version"], capture_output=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError) as exc:
        pytest.skip(f"the rerun viewer binary cannot run here: {exc}")
    port = _free_port()
    proc = subprocess.Popen(
        [exe, "--test-receive", "--bind", "127.0.0.1", "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env={**os.environ, "RUST_LOG": "info"},
    )
    try:
        _wait_listening(port, proc)
        path = record_trial(
            spring, tmp_path_factory.mktemp("live") / "t.rrd", live_uri=f"rerun+http://127.0.0.1:{port}/proxy"
        )
        yield LiveStream(proc, path)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


def test_a_viewer_that_is_not_there_is_warned_about_and_skipped(spring: TrialResult, tmp_path: Path) -> None:
    uri = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    t0 = time.monotonic()
    with pytest.warns(RuntimeWarning, match="no rerun viewer listens"):
        path = record_trial(spring, tmp_path / "t.rrd", live_uri=uri)
    assert time.monotonic() - t0 < 2.0  # no gRPC sink waiting out its connection timeout
    assert path is not None and "position_mm" in read(path)
    with warnings.catch_warnings(record=True), pytest.warns(RuntimeWarning, match="not recorded"):
        assert record_trial(spring, None, live_uri=uri) is None


# ------------------------------------------------------------------------------------ view


@pytest.fixture
def two_files(spring: TrialResult, rigid: TrialResult, tmp_path: Path) -> Path:
    record_trial(spring, tmp_path / "run" / "rrd" / "a.rrd")
    record_trial(rigid, tmp_path / "run" / "rrd" / "b.rrd")
    return tmp_path / "run"


def test_view_says_why_without_a_display(
    two_files: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        pytest.skip("these always have a display")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert view([two_files]) == 1
    err = capsys.readouterr().err
    assert "no display" in err and "2 .rrd file(s)" in err


def test_view_rejects_what_is_not_a_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert view([tmp_path / "missing"]) == 2
    (tmp_path / "notes.txt").write_text("x")
    assert view([tmp_path / "notes.txt"]) == 2
    (tmp_path / "empty").mkdir()
    assert view([tmp_path / "empty"]) == 2
    assert "no such file" in capsys.readouterr().err


def _fake_viewer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A stand-in for the viewer process (no display here): it records how it was started and
    reads any layout file it was given with rerun's reader, while that file still exists."""
    seen = tmp_path / "argv.json"
    script = tmp_path / "fake_viewer.py"
    script.write_text(
        "import json, sys\n"
        "from rerun.chunk import RrdReader\n"
        "rbl = [a for a in sys.argv[1:] if a.endswith('.rbl')]\n"
        "apps = [b.application_id for f in rbl for b in RrdReader(f).blueprints()]\n"
        f"json.dump({{'argv': sys.argv[1:], 'apps': apps}}, open({str(seen)!r}, 'w'))\n"
        "sys.exit(7)\n"
    )
    launcher = tmp_path / "viewer"
    launcher.write_text(f'#!/bin/sh\nexec {sys.executable} {script} "$@"\n')
    launcher.chmod(0o755)
    monkeypatch.setenv("RERUN_CLI_PATH", str(launcher))
    monkeypatch.setenv("DISPLAY", ":99")
    return seen


def test_view_starts_a_viewer_of_its_own_on_loopback_with_the_files_as_they_are(
    two_files: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = _fake_viewer(tmp_path, monkeypatch)
    assert view([two_files]) == 7  # the viewer's exit code
    argv = json.loads(seen.read_text())["argv"]
    # loopback only; a viewer of its own even where something holds rerun's default port
    assert argv[: len(VIEWER_OPTIONS)] == list(VIEWER_OPTIONS)
    assert argv[:4] == ["--bind", "127.0.0.1", "--port", "auto"]
    assert [Path(a).name for a in argv if a.endswith(".rrd")] == ["a.rrd", "b.rrd"]
    assert not [a for a in argv if a.endswith(".rbl")]  # each file brings its own layout


def test_view_gives_a_layout_to_recordings_made_without_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    old = tmp_path / "old.rrd"  # as recordings were written before the layout went into the file
    rec = rr.RecordingStream("crawler", recording_id="old")
    rec.save(old)
    rec.log("position_mm", rr.Scalars([1.0, 2.0]))
    rec.disconnect()
    assert RrdReader(old).blueprints() == []
    seen = _fake_viewer(tmp_path, monkeypatch)
    assert view([old]) == 7
    got = json.loads(seen.read_text())
    assert got["apps"] == ["crawler"]  # an .rbl of the default layout for its application
    assert not [a for a in got["argv"] if a.endswith(".rbl") and Path(a).exists()]  # cleaned up after


def test_crawler_view_of_a_bad_path_is_one_line_and_exit_2(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "crawler", "view", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "no such file" in proc.stderr
    assert "Traceback" not in proc.stderr


# ------------------------------------------------------------------------------- the layout


def blueprint_views(path: Path) -> dict[str, dict[str, Any]]:
    """The views of the blueprint stored in an .rrd file, by view id: class, name, origin, and the
    time range and axes set on each (rerun's reader, the blueprint store of the file)."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    views: dict[str, dict[str, Any]] = {}
    for chunk in reader.stream(store=store):
        parts = chunk.entity_path.strip("/").split("/")
        if parts[0] != "view":
            continue
        batch = chunk.to_record_batch()
        row = {f.name: batch.column(i)[0].as_py() for i, f in enumerate(batch.schema) if ":" in f.name}
        views.setdefault(parts[1], {}).update(row)
    return views


def test_every_recording_carries_its_layout_first(spring: TrialResult, tmp_path: Path) -> None:
    path = record_trial(spring, tmp_path / "t.rrd") or Path()
    app_id = case_application_id(spring.spec.case_name)  # one application, and so one layout, per case
    assert app_id == "crawler: spring 7_54 N mm"  # as rerun takes it, without renaming it
    assert [b.application_id for b in RrdReader(path).blueprints()] == [app_id]
    assert [r.application_id for r in RrdReader(path).recordings()] == [app_id]
    exe = viewer_binary()
    if exe is not None:  # what a user would run to see it: `rerun rrd print` lists a Blueprint store
        out = subprocess.run([exe, "rrd", "print", str(path)], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        stores = re.findall(r"StoreId\(\s*(Blueprint|Recording),", out.stdout)
        # the layout before anything of the recording: a viewer has it before it could guess one
        assert stores and stores[0] == "Blueprint" and "Recording" in stores
    views = blueprint_views(path)
    origins = sorted(
        v["ViewBlueprint:space_origin"][0] for v in views.values() if "ViewBlueprint:space_origin" in v
    )
    # positions, currents and deflection twice (at the cursor, whole trial); the rest once
    assert origins == sorted(
        ["position_mm"] * 2
        + ["current_a"] * 2
        + ["deflection_mm"] * 2
        + ["distance_mm", "speed_mm_s", "slip_mm", "scene", "trial"]
    )


def test_views_follow_the_time_cursor_over_a_few_cycles(spring: TrialResult, tmp_path: Path) -> None:
    views = blueprint_views(record_trial(spring, tmp_path / "t.rrd") or Path()).values()
    period_ns = 1e9 / spring.spec.frequency_hz
    windowed = [v for v in views if "VisibleTimeRanges:ranges" in v]
    assert sorted(v["ViewBlueprint:space_origin"][0] for v in windowed) == [
        "current_a",
        "deflection_mm",
        "position_mm",
    ]
    for v in windowed:
        (entry,) = v["VisibleTimeRanges:ranges"]
        assert entry["timeline"] == TIMELINE
        start, end = entry["range"]["start"], entry["range"]["end"]
        assert start == pytest.approx(-CURSOR_CYCLES_BEFORE * period_ns, rel=1e-6)
        assert end == pytest.approx(CURSOR_CYCLES_AFTER * period_ns, rel=1e-6)
        assert v["TimeAxis:view_range"] == [{"start": start, "end": end}]  # the x axis scrolls too
        assert "cycles at the cursor" in v["ViewBlueprint:display_name"][0]
    whole = [v for v in views if "whole trial" in v.get("ViewBlueprint:display_name", [""])[0]]
    assert len(whole) == 3 and not any("VisibleTimeRanges:ranges" in v for v in whole)


def test_axes_are_readable_and_the_current_sign_is_stated(spring: TrialResult, tmp_path: Path) -> None:
    views = blueprint_views(record_trial(spring, tmp_path / "t.rrd") or Path()).values()
    by_origin: dict[str, list[dict[str, Any]]] = {}
    for v in views:
        if "ViewBlueprint:space_origin" in v:
            by_origin.setdefault(v["ViewBlueprint:space_origin"][0], []).append(v)
    a = spring.spec.amplitude_mm
    for v in by_origin["position_mm"]:  # the stroke and a margin, not a band of solid colour
        assert v["ScalarAxis:range"] == [[pytest.approx(-1.3 * a), pytest.approx(1.3 * a)]]
    (speed,) = by_origin["speed_mm_s"]
    lo, hi = speed["ScalarAxis:range"][0]
    assert lo == 0.0 and hi >= 2.5 * 4 * a * spring.spec.frequency_hz and hi in (200.0, 250.0, 500.0)
    assert spring.mean_speed_mm_s < hi  # the trial's speed is on the axis
    for v in by_origin["current_a"]:
        assert "+ pushes the slider forward" in v["ViewBlueprint:display_name"][0]
    # slip and deflection are apart, each on its own axes
    assert len(by_origin["slip_mm"]) == 1 and "slip_deflection_mm" not in by_origin
    # deflection: symmetric, above the trial's peak, at 1, 1.5 or 2 × 10^k (the viewer labels
    # powers of ten only: an autoscaled ±0.5 mm was labelled "0" alone)
    peak_mm = float(np.abs(spring.telemetry.spring_deflection_m).max()) * 1e3
    for v in by_origin["deflection_mm"]:
        ((lo, hi),) = v["ScalarAxis:range"]
        assert lo == -hi and peak_mm < hi <= 2.0 * 10 ** math.ceil(math.log10(1.15 * peak_mm))
        assert round(hi / 10 ** math.floor(math.log10(hi)), 6) in (1.0, 1.5, 2.0)


def test_ground_and_wedges_stand_out_on_the_dark_background(spring: TrialResult, tmp_path: Path) -> None:
    robot = read(record_trial(spring, tmp_path / "t.rrd") or Path())["scene/robot"].static
    labels = robot["LineStrips2D:labels"]
    colors = robot["LineStrips2D:colors"]  # 0xRRGGBBAA

    def luminance(rgba: int) -> float:
        r, g, b = (rgba >> 24) & 255, (rgba >> 16) & 255, (rgba >> 8) & 255
        return 0.2126 * r + 0.7152 * g + 0.0722 * b

    for name in ("rear wedge", "front wedge", "ground"):
        assert luminance(colors[labels.index(name)]) > 150, name  # the viewer's background is near black


def test_recordings_are_named_by_the_campaigns_case(spring: TrialResult, tmp_path: Path) -> None:
    path = record_trial(spring, tmp_path / "t.rrd", case_name="linear, normal") or Path()
    entities = read(path)
    assert entities["__properties"].static["RecordingInfo:name"] == [
        "linear, normal · rep 0 · seed 1 · completed"
    ]
    # listed by its id until the viewer has loaded it: the id says which trial it is too
    (entry,) = RrdReader(path).recordings()
    assert entry.recording_id.startswith("linear, normal · rep 0 · ")
    other = record_trial(spring, tmp_path / "u.rrd", case_name="linear, normal") or Path()
    assert RrdReader(other).recordings()[0].recording_id != entry.recording_id  # never merged
    assert (
        entities["trial"]
        .static["TextDocument:text"][0]
        .startswith("# linear, normal (spring 7.54 N/mm), repetition 0 (seed 1)")
    )


# ------------------------------------------------------------------------ campaign overview


def test_a_campaign_names_every_recording_and_writes_an_overview(tmp_path: Path) -> None:
    """A real campaign through the command line: its recordings carry the table's case names, and
    campaign.rrd compares its trials (crawl time per case, distance against time of every trial)."""
    toml = tmp_path / "c.toml"
    toml.write_text(
        'name = "small"\nreps = 2\n[trial]\ndistance_mm = 300.0\n'
        '[[case]]\nname = "linear, hard"\nspine = "spring"\nstiffness_n_per_mm = 16.42\n'
        '[[case]]\nname = "rigid"\nspine = "rigid"\n'
    )
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "crawler", "campaign", str(toml), "--out", str(out), "--workers", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    names = sorted(
        read(f)["__properties"].static["RecordingInfo:name"][0] for f in sorted((out / "rrd").glob("*.rrd"))
    )
    assert names == [
        f"{case} · rep {r} · seed {1 + r} · completed" for case in ("linear, hard", "rigid") for r in (0, 1)
    ]
    overview = out / CAMPAIGN_RRD
    reader = RrdReader(overview)
    assert [b.application_id for b in reader.blueprints()] == [CAMPAIGN_APPLICATION_ID]
    (entry,) = reader.recordings()
    assert entry.application_id == CAMPAIGN_APPLICATION_ID
    entities = read(overview)
    assert entities["__properties"].static["RecordingInfo:name"] == ["small · 4 trials · overview"]
    for f in sorted((out / "rrd").glob("*.rrd")):  # each case its own application: grouped, own axes
        (entry,) = RrdReader(f).recordings()
        assert entry.application_id in (case_application_id("linear, hard"), case_application_id("rigid"))
    with ResultsStore.open(out) as store:
        rows = store.rows()
    for n, case in ((1, "linear_hard"), (2, "rigid")):
        times = [r["time_s"] for r in rows if _slug(r["case_name"]) == case]
        bar = entities[f"crawl_time_s/{n}_{case}"].static
        assert bar["BarChart:values"][0]["buffer"] == [pytest.approx(np.mean(times))]
        assert bar["BarChart:abscissa"][0]["buffer"] == [pytest.approx(n - 0.4)]  # centred on n
        for rep in (0, 1):
            e = entities[f"distance_mm/{n}_{case}/rep{rep}"]
            row = next(r for r in rows if _slug(r["case_name"]) == case and r["repetition"] == rep)
            t_s, dist = read_series(out / row["rrd"], "distance_mm")  # the trial's own series
            np.testing.assert_allclose(e.time_s, t_s, atol=1e-9)
            np.testing.assert_allclose(scalars(e)[:, 0], dist[:, 0])
            assert dist[-1, 0] == pytest.approx(300.0, abs=5.0)  # the course, reached
    patterns = {
        re.sub(r"rep\d+$", "rep<r>", re.sub(r"/\d+_[^/]+", "/<n>_<case>", name))
        for name in entities
        if name != "__properties"
    }
    assert patterns == set(CAMPAIGN_PATHS)  # what docs/results.md documents
    text = entities["cases"].static["TextDocument:text"][0]
    assert "| 1 | linear, hard |" in text and "| 2 | rigid |" in text
    # `crawler view` shows the overview first (the viewer shows the last file it loads)
    assert rrd_files([out])[-1] == overview


def test_an_overview_needs_two_recorded_trials(spring: TrialResult, tmp_path: Path) -> None:
    record_trial(spring, tmp_path / "rrd" / "a.rrd")
    rows = [{"case_name": "a", "repetition": 0, "status": "completed", "time_s": 1.0, "rrd": "rrd/a.rrd"}]
    assert record_campaign_overview(tmp_path, rows, {}) is None
    assert not (tmp_path / CAMPAIGN_RRD).exists()


def test_a_damaged_trial_recording_warns_instead_of_stopping_the_campaign(
    spring: TrialResult, tmp_path: Path
) -> None:
    record_trial(spring, tmp_path / "rrd" / "a.rrd")
    (tmp_path / "rrd" / "b.rrd").write_bytes(b"not a recording")
    rows: list[dict[str, Any]] = [
        {"case_name": c, "repetition": 0, "status": "completed", "time_s": 1.0, "rrd": f"rrd/{c}.rrd"}
        | {"spine": "rigid", "stiffness_n_per_mm": None, "phase_deg": 180.0}
        for c in ("a", "b")
    ]
    with pytest.warns(RuntimeWarning, match="overview was not written: .*b.rrd.*Not an RRD file"):
        assert record_campaign_overview(tmp_path, rows, {}) is None


# ------------------------------------------------------------------------- last: the live stream


def test_live_stream_reaches_a_viewer_and_the_file_is_written(live_stream: LiveStream) -> None:
    # Last in the module: the receiver has been waiting out its idle timeout meanwhile.
    proc = live_stream.receiver
    out, _ = proc.communicate(timeout=60)
    log = out.decode(errors="replace")
    assert proc.returncode == 0, log
    assert "Received first message" in log
    path = live_stream.path
    assert path is not None and set(read(path)) - {"__properties"} == set(ENTITY_PATHS)
