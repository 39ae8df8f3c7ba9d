"""Rerun recordings of crawl trials: one .rrd per trial, its plots and 2D scene on the trial's clock.

Cost is the design constraint: a sim trial takes about 0.1 s and a recording must add under a
tenth of that (bench/rerun_bench.py). So every series goes as whole columns built from Arrow
arrays, each chunk goes to rerun as soon as it is built (rerun encodes it on its own thread while
the next is built), what never changes (styles, sizes) is built once per process, and series are
capped at `DEFAULT_MAX_RATE_HZ` (slow ones at `SLOW_RATE_HZ`): the sim samples at 1 kHz, far more
than a 2.2 Hz drive and its ~11 Hz spring ringing need. A capped series keeps every k-th sample,
exact; `max_rate_hz=None` records every one. Each trial has its own `RecordingStream` and sink.

Every file carries its layout (`trials.layout.default_blueprint`, written first, as the default
blueprint), so `rerun FILE.rrd` opens with it as `crawler view` (`trials.viewer`) does; a campaign
adds `campaign.rrd`, one recording that compares its trials (`trials.overview`), under an
application of its own because the viewer keeps one layout per application.

Units are those users think in (mm, mm/s, A), and each entity path names its unit. The 2D scene
is a side view in mm, x forward and y down (rerun's 2D convention, so heights are negative), in a
frame that follows the robot: x = 0 is the robot's centre averaged over one drive period, so the
bodies surge and the ground marks slide backward as it crawls.
"""

from __future__ import annotations

import functools
import json
import math
import re
import socket
import uuid
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pyarrow as pa
import rerun as rr
from numpy.typing import NDArray
from rerun.chunk import Chunk, RrdReader

from hal.robot import TelemetryBlock
from trials.layout import TIMELINE, Geometry, axis_bound, set_sinks_with_layout
from trials.spec import TrialSpec
from trials.trial import TrialResult

__all__ = [
    "APPLICATION_ID",
    "DEFAULT_MAX_RATE_HZ",
    "ENTITY_PATHS",
    "SLOW_RATE_HZ",
    "case_application_id",
    "default_recording_name",
    "open_sinks",
    "read_series",
    "readable_id",
    "record_trial",
    "summary_markdown",
]

FloatArray = NDArray[np.float64]
APPLICATION_ID = "crawler"  # trials' recordings are "crawler: CASE": the viewer keeps one layout per
# application, and the trials of one case share their axes' ranges (spine deflection differs 10×
# between Table 3's springs); the viewer also lists recordings grouped by application, so by case.
# Series sampled faster are thinned to every k-th sample. At 100 Hz (Nyquist 50 Hz) a default sim
# trial keeps all of the spine deflection's and slider positions' power (ringing peaks near 11 Hz)
# and 98 % of the currents'.
DEFAULT_MAX_RATE_HZ = 100.0
SLOW_RATE_HZ = 25.0  # the cap for series that change over a drive period (distance, speed)


# --------------------------------------------------------------------------------- the series

Rgb = tuple[int, int, int]
REAR, FRONT = (31, 119, 180), (255, 127, 14)
REAR_LIGHT, FRONT_LIGHT = (140, 190, 230), (255, 200, 140)
GROUND, WHEEL = (200, 200, 200), (120, 120, 120)


@dataclass(frozen=True, slots=True)
class _Series:
    """One plotted entity; series that share a plot share an entity (and so one time column)."""

    path: str
    doc: str
    names: tuple[str, ...]
    colors: tuple[Rgb, ...]
    widths: tuple[float, ...]
    values: Callable[[TelemetryBlock, slice, float], FloatArray]  # (telemetry, rows, period s) -> (n, k)
    slow: bool = False  # changes over a drive period, not within one: SLOW_RATE_HZ is enough


SERIES: tuple[_Series, ...] = (
    _Series(
        "position_mm",
        "slider positions on their slides, commanded and measured, rear and front (mm, 0 = centre of travel)",
        ("rear commanded", "rear measured", "front commanded", "front measured"),
        (REAR_LIGHT, REAR, FRONT_LIGHT, FRONT),
        (1.0, 2.0, 1.0, 2.0),
        lambda t, i, _p: (
            np.column_stack([t.command_m[i, 0], t.position_m[i, 0], t.command_m[i, 1], t.position_m[i, 1]])
            * 1e3
        ),
    ),
    _Series(
        "distance_mm",
        "distance travelled since the trial started (mm)",
        ("distance",),
        ((44, 160, 44),),
        (2.0,),
        lambda t, i, _p: t.distance_m[i, None] * 1e3,
        slow=True,
    ),
    _Series(
        "speed_mm_s",
        "crawl speed: the distance's rate of change over one drive period, centred (mm/s)",
        ("speed",),
        ((148, 103, 189),),
        (2.0,),
        lambda t, i, p: _windowed_rate(t.time_s, t.distance_m, t.time_s[i], p)[:, None] * 1e3,
        slow=True,
    ),
    _Series(
        "current_a",
        "servo motor currents, rear and front (A; signed: positive while the servo pushes its slider "
        "forward on the slide, negative while it pulls it back, the stroke that drives the robot; the "
        "results' mean current is of the magnitude)",
        ("rear", "front"),
        (REAR, FRONT),
        (1.5, 1.5),
        lambda t, i, _p: t.current_a[i, :2],
    ),
    _Series(
        "slip_mm",
        "cumulative backward travel of each wedge foot on the ground, rear and front (mm; sim only)",
        ("rear foot slip", "front foot slip"),
        (REAR, FRONT),
        (1.5, 1.5),
        lambda t, i, _p: t.foot_slip_m[i, :2] * 1e3,
        slow=True,
    ),
    _Series(
        "deflection_mm",
        "the spine's deflection: front minus rear body displacement, 0 when rigid (mm; sim only)",
        ("spine deflection",),
        ((214, 39, 40),),
        (1.5,),
        lambda t, i, _p: t.spring_deflection_m[i, None] * 1e3,
    ),
)

SCENE_PATHS: dict[str, str] = {
    "scene/robot": "line strips, in this order: rear body, front body, rear wedge, front wedge "
    "(vertical back face, tip on the ground), spine (a zigzag spring, or a straight bar when rigid), "
    "and the ground line with a mark every Geometry.ground_mark_m (sliding back as the robot crawls)",
    "scene/wheels": "the passive wheels, two per body in the side view (points of the wheel radius)",
}
DOCUMENT_PATHS: dict[str, str] = {
    "trial": "the trial's result and spec: tables, then TrialResult.as_dict() as a JSON block "
    "(static Markdown)",
}

ENTITY_PATHS: dict[str, str] = {**{s.path: s.doc for s in SERIES}, **SCENE_PATHS, **DOCUMENT_PATHS}
"""Every entity path a recording may hold, with what it shows. Series are on the `trial_time`
timeline (at most `DEFAULT_MAX_RATE_HZ` unless asked otherwise); the scene at
`Geometry.scene_rate_hz`, only where the robot reports its bodies' positions (the sim); a series
the robot does not measure at all (slip, deflection on a real device) is left out."""


# ---------------------------------------------------------------------------------- numerics


def _windowed_rate(time_s: FloatArray, y: FloatArray, at_s: FloatArray, width_s: float) -> FloatArray:
    """dy/dt averaged over a centred window of `width_s` (narrower at the ends) around each of
    `at_s`: a smoothed derivative that needs no uniform sampling and removes the drive's ripple."""
    ok = np.isfinite(y) & np.isfinite(time_s)
    if ok.sum() < 2:
        return np.full(len(at_s), math.nan)
    tf, yf = time_s[ok], y[ok]
    lo = np.clip(at_s - width_s / 2, tf[0], tf[-1])
    hi = np.clip(at_s + width_s / 2, tf[0], tf[-1])
    span = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = (np.interp(hi, tf, yf) - np.interp(lo, tf, yf)) / span
    return np.where(span > 0, rate, math.nan)


def _windowed_mean(time_s: FloatArray, y: FloatArray, at_s: FloatArray, width_s: float) -> FloatArray:
    """The mean of y over a window of `width_s` centred on each of `at_s`, narrowed symmetrically
    near the ends so that it stays centred (trapezoid rule)."""
    integral = np.concatenate([[0.0], np.cumsum(np.diff(time_s) * (y[1:] + y[:-1]) / 2)])
    half = np.clip(np.minimum(at_s - time_s[0], time_s[-1] - at_s), 0.0, width_s / 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (np.interp(at_s + half, time_s, integral) - np.interp(at_s - half, time_s, integral)) / (
            2 * half
        )
    return np.where(half > 0, mean, np.interp(at_s, time_s, y))


def _stride(time_s: FloatArray, max_rate_hz: float | None) -> int:
    """Every how many samples to record so that the series stay at or below `max_rate_hz`."""
    if max_rate_hz is None or len(time_s) < 2:
        return 1
    span = float(time_s[-1] - time_s[0])
    rate = (len(time_s) - 1) / span if span > 0 else math.inf
    return max(1, math.ceil(rate / max_rate_hz - 1e-9))


def _scene_rows(time_s: FloatArray, rate_hz: float) -> NDArray[np.intp]:
    """Indices of the samples that become scene frames: the first sample at or after each frame time."""
    if not len(time_s):
        return np.zeros(0, dtype=np.intp)
    frames = np.arange(time_s[0], time_s[-1] + 1e-12, 1.0 / rate_hz)
    return np.unique(np.searchsorted(time_s, frames - 1e-9))


# ------------------------------------------------------------------------------------ chunks

_VEC2_TYPE = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
_STRIP_TYPE = pa.list_(pa.field("item", _VEC2_TYPE, nullable=False))


def _static(path: str, archetype: rr.AsComponents) -> Chunk:
    """A static chunk of one row holding `archetype` (built once and reused: sending a prepared
    chunk costs a small fraction of a `log` call)."""
    columns = [b.partition([len(b.as_arrow_array())]) for b in archetype.as_component_batches()]
    return Chunk.from_columns(path, indexes=[], columns=columns)


def _strips(points: FloatArray, sizes: tuple[int, ...]) -> Any:
    """Frames of line strips as one Arrow array: `points` (n frames, sum(sizes), 2), each frame cut
    into strips of `sizes` points. Built directly because rerun's converter walks strips in Python,
    which would cost more than the rest of the scene."""
    n = points.shape[0]
    values = pa.array(points.astype(np.float32).ravel(), type=pa.float32())
    vec = pa.FixedSizeListArray.from_arrays(values, type=_VEC2_TYPE)
    offsets = np.concatenate([[0], np.cumsum(np.tile(np.asarray(sizes), n))]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), vec, type=_STRIP_TYPE)


def _column(descriptor: rr.ComponentDescriptor, batch: Any, rows: int, per_row: int) -> rr.ComponentColumn:
    """`rows` rows of `per_row` instances each, from a batch of rows × per_row: the archetypes'
    `columns()` do the same with much validation, which costs more than the data here."""
    offsets = np.arange(0, rows * per_row + 1, per_row, dtype=np.int32)
    return rr.ComponentColumn(descriptor, batch, offsets=offsets)


_SCALARS = rr.Scalars.descriptor_scalars()
_STRIPS = rr.LineStrips2D.descriptor_strips()
_POSITIONS = rr.Points2D.descriptor_positions()


@functools.cache
def _series_styles() -> dict[str, Chunk]:
    return {
        s.path: _static(s.path, rr.SeriesLines(names=s.names, colors=s.colors, widths=s.widths))
        for s in SERIES
    }


def _series_chunks(tel: TelemetryBlock, period_s: float, max_rate_hz: float | None) -> Iterator[Chunk]:
    slow_rate_hz = None if max_rate_hz is None else min(max_rate_hz, SLOW_RATE_HZ)
    clocks = {
        slow: (rows, [rr.TimeColumn(TIMELINE, duration=tel.time_s[rows])])
        for slow, rate in ((False, max_rate_hz), (True, slow_rate_hz))
        for rows in [slice(None, None, _stride(tel.time_s, rate))]
    }
    styles = _series_styles()
    for s in SERIES:
        rows, times = clocks[s.slow]
        values = s.values(tel, rows, period_s)
        if not np.isfinite(values).any():
            continue  # not measured by this robot (a real device reports no slip or deflection)
        yield styles[s.path]
        column = _column(_SCALARS, rr.components.ScalarBatch(values.ravel()), *values.shape)
        yield Chunk.from_columns(s.path, indexes=times, columns=[column])


@functools.cache
def _scene_styles(geo: Geometry, spring: bool) -> tuple[Chunk, ...]:
    """What does not change over a trial: colours, widths and labels of each strip; wheel size."""
    # Light on the viewer's dark background: the wedges in their body's light colour, the ground
    # in light grey (black and dark grey all but vanished there).
    spine = ((214, 39, 40), 0.6, "spring") if spring else ((170, 170, 170), 2.0, "rigid spine")
    return (
        _static(
            "scene/robot",
            rr.LineStrips2D.from_fields(
                colors=[REAR, FRONT, REAR_LIGHT, FRONT_LIGHT, spine[0], GROUND],
                radii=[1.0, 1.0, 0.8, 0.8, spine[1], 0.6],
                labels=["rear body", "front body", "rear wedge", "front wedge", spine[2], "ground"],
                show_labels=False,
                draw_order=10.0,
            ),
        ),
        _static(
            "scene/wheels",
            rr.Points2D.from_fields(radii=geo.wheel_radius_m * 1e3, colors=WHEEL, draw_order=5.0),
        ),
    )


SPRING_CORNERS = 8  # of the zigzag that draws a spring spine


def _scene_chunks(result: TrialResult, geo: Geometry, period_s: float) -> Iterator[Chunk]:
    """The robot as 2D geometry over time; nothing if its bodies are not measured (a real robot)."""
    tel = result.telemetry
    rows = _scene_rows(tel.time_s, geo.scene_rate_hz)
    rows = rows[
        np.isfinite(tel.body_x_m[rows]).all(axis=1) & np.isfinite(tel.position_m[rows, :2]).all(axis=1)
    ]
    if not rows.size:
        return
    yield from _scene_styles(geo, result.spec.spine == "spring")
    mm = 1e3
    spacing, length, height = geo.body_spacing_m * mm, geo.body_length_m * mm, geo.body_height_m * mm
    r, base, wedge = geo.wheel_radius_m * mm, geo.wheel_base_m * mm, geo.wedge_width_m * mm
    n = len(rows)
    # The frame follows the robot's centre averaged over one drive period (from every 5th sample:
    # plenty for a window of hundreds of milliseconds).
    sub = np.arange(rows[0], rows[-1] + 1, 5)
    sub = sub[np.isfinite(tel.body_x_m[sub, 0])]
    origin = (
        _windowed_mean(tel.time_s[sub], tel.body_x_m[sub, 0] * mm, tel.time_s[rows], period_s) + spacing / 2
    )
    body = tel.body_x_m[rows] * mm + np.array([0.0, spacing]) - origin[:, None]  # (n, 2) centres
    slider = body + tel.position_m[rows, :2] * mm  # (n, 2) wedge centres
    body_y = -(r + height / 2)
    times = [rr.TimeColumn(TIMELINE, duration=tel.time_s[rows])]

    box = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]) * np.array([length / 2, height / 2])
    # each body's height and pitch where the plant reports them (the 2D sim), else level on the floor
    pose = np.nan_to_num(tel.body_pose[rows])
    lift, cos, sin = pose[..., 0] * mm, np.cos(pose[..., 1])[..., None], np.sin(pose[..., 1])[..., None]
    bodies = np.empty((n, 2, 5, 2))  # corners turned by the pitch (nose up is up, and y points down)
    bodies[..., 0] = body[:, :, None] + box[:, 0] * cos + box[:, 1] * sin
    bodies[..., 1] = body_y - lift[..., None] - box[:, 0] * sin + box[:, 1] * cos
    tri = np.array([[-wedge / 2, -r], [wedge / 2, -r], [-wedge / 2, 0.0], [-wedge / 2, -r]])
    wedges = np.empty((n, 2, 4, 2))
    wedges[..., 0] = slider[:, :, None] + tri[:, 0]
    wedges[..., 1] = tri[:, 1]
    corners = SPRING_CORNERS if result.spec.spine == "spring" else 0
    zig = np.zeros(corners + 2)
    zig[1:-1] = np.where(np.arange(corners) % 2 == 0, -1.0, 1.0) * height / 4
    left, right = body[:, 0] + length / 2, body[:, 1] - length / 2
    spine = np.empty((n, corners + 2, 2))
    spine[..., 0] = left[:, None] + (right - left)[:, None] * np.linspace(0.0, 1.0, corners + 2)
    along = np.linspace(0.0, 1.0, corners + 2)  # from the rear body's lift to the front's
    spine[..., 1] = body_y + zig - lift[:, :1] - (lift[:, 1:] - lift[:, :1]) * along
    # The ground: along y = 0, dipping into a hatch mark every ground_mark_m, fixed to the ground.
    (x_lo, x_hi), _ = geo.view_range_mm()
    mark = geo.ground_mark_m * mm
    count = math.ceil((x_hi - x_lo) / mark) + 1  # from at or left of x_lo to at or right of x_hi
    first = np.floor((origin + x_lo) / mark)
    mark_x = (first[:, None] + np.arange(count)) * mark - origin[:, None]  # (n, count) in the frame
    ground = np.zeros((n, count, 3, 2))
    ground[..., 0] = mark_x[..., None] + np.array([0.0, -4.0, 0.0])
    ground[..., 1, 1] = 6.0
    parts = (bodies.reshape(n, 10, 2), wedges.reshape(n, 8, 2), spine, ground.reshape(n, 3 * count, 2))
    strips = _strips(np.concatenate(parts, axis=1), (5, 5, 4, 4, corners + 2, 3 * count))
    yield Chunk.from_columns(
        "scene/robot", times, [_column(_STRIPS, rr.components.LineStrip2DBatch(strips), n, 6)]
    )

    axle = np.array([-base / 2, base / 2])  # the axles sit height/2 below the body's centre
    wheel_x = (body[:, :, None] + axle * cos + height / 2 * sin).reshape(n, 4)
    wheel_y = (body_y - lift[..., None] - axle * sin + height / 2 * cos).reshape(n, 4)
    wheels = np.stack([wheel_x, wheel_y], axis=-1).reshape(-1, 2).astype(np.float32)
    yield Chunk.from_columns(
        "scene/wheels", times, [_column(_POSITIONS, rr.components.Position2DBatch(wheels), n, 4)]
    )


# ---------------------------------------------------------------------------------- documents


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.{digits}g}" if math.isfinite(value) else "—"
    if isinstance(value, list | tuple):
        return ", ".join(_fmt(v, digits) for v in value)
    return str(value)


def _case_title(spec: TrialSpec, case_name: str | None) -> str:
    """The case as the results table names it, with the spine it stands for when that says more
    ("linear, hard (spring 16.42 N/mm)")."""
    if not case_name or case_name == spec.case_name:
        return spec.case_name
    return f"{case_name} ({spec.case_name})"


def summary_markdown(result: TrialResult, case_name: str | None = None) -> str:
    """The trial's result and spec as Markdown: what the recording's document view shows.
    `case_name` is the campaign's name for the case (the results table's), if it has one."""
    spec = result.spec
    lines = [
        f"# {_case_title(spec, case_name)}, repetition {spec.repetition} (seed {spec.seed})",
        "",
        f"**{result.status}**" + (f": {result.reason}" if result.reason else ""),
        "",
        "| result | value |",
        "|---|---|",
    ]
    rows: list[tuple[str, Any]] = [
        ("crawl time (s)", result.time_s),
        ("distance (mm)", result.distance_mm),
        ("mean speed (mm/s)", result.mean_speed_mm_s),
        ("measured phase (°)", result.measured_phase_deg),
        ("mean absolute current rear, front (A)", result.mean_current_a),
        ("rms current rear, front (A)", result.rms_current_a),
        ("energy (J)", result.energy_j),
        ("cost of transport", result.cost_of_transport),
        ("foot slip rear, front (mm)", result.slip_mm),
        ("telemetry samples", len(result.telemetry)),
    ]
    lines += [f"| {name} | {_fmt(value)} |" for name, value in rows]
    for title, table in (("spec", spec.as_dict()), ("device", result.device), ("link", result.loss)):
        if table:
            lines += ["", f"| {title} | value |", "|---|---|"]
            lines += [f"| {k} | {_fmt(v, 6)} |" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def _document_chunk(result: TrialResult, case_name: str | None) -> Chunk:
    text = f"{summary_markdown(result, case_name)}\n```json\n{json.dumps(result.as_dict())}\n```\n"
    return _static("trial", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))


# --------------------------------------------------------------------------------- recording


def _listening(uri: str, timeout_s: float = 0.5) -> bool:
    """Whether anything listens at a rerun+http://host:port/proxy URI. A gRPC sink to nobody stalls
    the end of each recording for 5 s and then drops the data."""
    try:
        parts = urlsplit(uri)
        tls = parts.scheme in ("rerun", "rerun+https")  # rerun:// is rerun+https://
        host, port = parts.hostname or "127.0.0.1", parts.port or (443 if tls else 9876)
    except ValueError:
        return False
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def open_sinks(path: Path | None, live_uri: str | None, what: str) -> list[rr.FileSink | rr.GrpcSink]:
    """Where a recording goes: the file at `path` (its folder made) and a viewer at `live_uri`; a
    viewer that is not listening is warned about and skipped, so that a run does not stall on it."""
    sinks: list[rr.FileSink | rr.GrpcSink] = []
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(path))
    if live_uri is not None:
        if _listening(live_uri):
            sinks.append(rr.GrpcSink(live_uri))
        else:
            warnings.warn(
                f"no rerun viewer listens at {live_uri} (start one with `rerun --bind 127.0.0.1`); "
                + (
                    f"the {what} goes to its file only" if path is not None else f"the {what} is not recorded"
                ),
                RuntimeWarning,
                stacklevel=3,
            )
    return sinks


def case_application_id(case_name: str) -> str:
    """The application id of a case's recordings, `crawler: CASE` in the letters, digits, spaces,
    `_` and `-` that rerun takes as they are ("linear, hard" -> `crawler: linear hard`, "spring 7.54
    N/mm" -> `crawler: spring 7_54 N mm`): other characters it replaces itself, warning each time."""
    words = re.sub(r"[^A-Za-z0-9_-]+", " ", re.sub(r"(?<=\d)\.(?=\d)", "_", case_name)).split()
    return f"{APPLICATION_ID}: {' '.join(words) or 'case'}"


def readable_id(label: str) -> str:
    """A recording id that says what the recording is, unique all the same: the viewer lists a
    recording by its id until it has loaded it, and merges recordings that share one."""
    return f"{label} · {uuid.uuid4().hex[:8]}"


def default_recording_name(result: TrialResult, case_name: str | None = None) -> str:
    """How the viewer lists a trial: the case as the results table names it (`case_name`, the
    campaign's name; else the spine), repetition, seed and outcome."""
    spec = result.spec
    case = case_name or spec.case_name
    return f"{case} · rep {spec.repetition} · seed {spec.seed} · {result.status}"


def record_trial(
    result: TrialResult,
    path: Path | None,
    *,
    live_uri: str | None = None,
    application_id: str | None = None,
    case_name: str | None = None,
    recording_name: str | None = None,
    geometry: Geometry | None = None,
    max_rate_hz: float | None = DEFAULT_MAX_RATE_HZ,
) -> Path | None:
    """Record one trial to an .rrd file at `path` and/or stream it to a running viewer at `live_uri`
    (e.g. "rerun+http://127.0.0.1:9876/proxy"). Returns `path`, the file complete, or None if
    nothing was recorded. `case_name` is the campaign's name for the case ("linear, hard"): the
    recording is listed and titled by it, and its application is `case_application_id(case)`
    unless `application_id` says otherwise. `max_rate_hz=None` records every telemetry sample.

    The layout (`default_blueprint`) goes into the file and the stream first, as the application's
    default blueprint, so `rerun FILE.rrd` opens with it. A live viewer that is not listening is
    warned about and skipped (the file is still written), so a campaign does not stall when its
    viewer is closed."""
    geo = geometry or Geometry()
    path = Path(path) if path is not None else None
    sinks = open_sinks(path, live_uri, "trial")
    if not sinks:
        return None
    tel = result.telemetry
    spec = result.spec
    period_s = 1.0 / spec.frequency_hz if spec.frequency_hz > 0 else 0.5
    app_id = application_id or case_application_id(case_name or spec.case_name)
    deflection_mm = axis_bound(float(np.nanmax(np.abs(tel.spring_deflection_m), initial=0.0)) * 1e3)
    name = recording_name or default_recording_name(result, case_name)
    rec = rr.RecordingStream(
        app_id, recording_id=readable_id(f"{case_name or spec.case_name} · rep {spec.repetition}")
    )
    try:
        set_sinks_with_layout(rec, sinks, app_id, geo, period_s, spec.amplitude_mm, deflection_mm)
        rec.send_recording_name(name)
        # Each chunk goes as soon as it is built: rerun encodes it on its own thread meanwhile.
        if len(tel):
            for chunk in _series_chunks(tel, period_s, max_rate_hz):
                rec.send_chunks(chunk)
            for chunk in _scene_chunks(result, geo, period_s):
                rec.send_chunks(chunk)
        rec.send_chunks(_document_chunk(result, case_name))
    finally:
        rec.disconnect()  # writes the file's footer and closes it, ends the live stream
    return path


def read_series(path: Path, entity: str) -> tuple[FloatArray, FloatArray]:
    """One recorded series read back from an .rrd file: its times (s) and values (rows × k),
    in time order; empty arrays where the file has no such entity."""
    want = "/" + entity.lstrip("/")
    times: list[Any] = []
    values: list[Any] = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != want or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if TIMELINE not in names or "Scalars:scalars" not in names:
            continue
        times.append(batch.column(TIMELINE).to_numpy().astype(np.int64))
        col = batch.column("Scalars:scalars")
        values.append(np.asarray(col.to_pylist(), dtype=np.float64).reshape(len(col), -1))
    if not times:
        return np.zeros(0), np.zeros((0, 1))
    t_ns = np.concatenate(times)
    order = np.argsort(t_ns, kind="stable")
    return t_ns[order] * 1e-9, np.concatenate(values)[order]
