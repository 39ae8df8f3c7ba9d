"""Rerun recordings of crawl trials: one .rrd per trial, its plots and 2D scene on the trial's clock.

Cost is the design constraint: a sim trial takes about 0.1 s and a recording must add under a
tenth of that (bench/rerun_bench.py). So every series goes as whole columns built from Arrow
arrays, each chunk goes to rerun as soon as it is built (rerun encodes it on its own thread while
the next is built), what never changes (styles, sizes) is built once per process, and series are
capped at `DEFAULT_MAX_RATE_HZ` (slow ones at `SLOW_RATE_HZ`): the sim samples at 1 kHz, far more
than a 2.2 Hz drive and its ~11 Hz spring ringing need. A capped series keeps every k-th sample,
exact; `max_rate_hz=None` records every one. Each trial has its own `RecordingStream` and sink.

Every file carries its layout (`default_blueprint`, written first, as the default blueprint), so `rerun
FILE.rrd` opens with it as `crawler view` does; a campaign adds `campaign.rrd`, one recording that
compares its trials (`record_campaign_overview`), under an application of its own because the
viewer keeps one layout per application.

Units are those users think in (mm, mm/s, A), and each entity path names its unit. The 2D scene
is a side view in mm, x forward and y down (rerun's 2D convention, so heights are negative), in a
frame that follows the robot: x = 0 is the robot's centre averaged over one drive period, so the
bodies surge and the ground marks slide backward as it crawls.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray
from rerun.chunk import Chunk, RrdReader

from hal.robot import TelemetryBlock
from trials.spec import TrialSpec
from trials.trial import TrialResult

__all__ = [
    "APPLICATION_ID",
    "CAMPAIGN_APPLICATION_ID",
    "CAMPAIGN_PATHS",
    "CAMPAIGN_RRD",
    "DEFAULT_MAX_RATE_HZ",
    "ENTITY_PATHS",
    "SLOW_RATE_HZ",
    "TIMELINE",
    "VIEWER_OPTIONS",
    "Geometry",
    "RecordingError",
    "campaign_blueprint",
    "case_application_id",
    "default_blueprint",
    "default_recording_name",
    "read_series",
    "record_campaign_overview",
    "record_trial",
    "rrd_files",
    "summary_markdown",
    "view",
    "viewer_binary",
]

FloatArray = NDArray[np.float64]
APPLICATION_ID = "crawler"  # trials' recordings are "crawler: CASE": the viewer keeps one layout per
# application, and the trials of one case share their axes' ranges (spine deflection differs 10×
# between Table 3's springs); the viewer also lists recordings grouped by application, so by case.
TIMELINE = "trial_time"  # a duration timeline: seconds since the trial's start, on the robot's clock
# Series sampled faster are thinned to every k-th sample. At 100 Hz (Nyquist 50 Hz) a default sim
# trial keeps all of the spine deflection's and slider positions' power (ringing peaks near 11 Hz)
# and 98 % of the currents'.
DEFAULT_MAX_RATE_HZ = 100.0
SLOW_RATE_HZ = 25.0  # the cap for series that change over a drive period (distance, speed)


class RecordingError(RuntimeError):
    """A recording that cannot be shown: a path that is not there or not an .rrd file."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Geometry:
    """Sizes for drawing the robot in the 2D scene (m), and the scene's frame rate.

    The defaults are the built-in sim's (sim/params.py, sim/model.py): trials never import the sim,
    so whoever draws another robot passes its numbers here."""

    body_spacing_m: float = 0.12  # centre to centre of the two bodies at rest
    body_length_m: float = 0.06  # the paper's half-body length (Table 2)
    body_height_m: float = 0.025
    wheel_radius_m: float = 0.010
    wheel_base_m: float = 0.05  # between the two wheels of one body
    wedge_width_m: float = 0.010
    ground_mark_m: float = 0.1  # spacing of the marks on the ground
    scene_rate_hz: float = 30.0  # the scene is a film: 30 frames/s is smooth and costs little

    def view_range_mm(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Visual bounds of the 2D view: the robot and a margin, (x range, y range) in mm."""
        half = (self.body_spacing_m + self.body_length_m) / 2 * 1e3 + 40.0
        top = (self.wheel_radius_m + self.body_height_m) * 1e3 + 20.0
        return (-half, half), (-top, 12.0)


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
    sinks: list[rr.FileSink | rr.GrpcSink] = []
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(path))
    live = live_uri is not None and _listening(live_uri)
    if live_uri is not None and not live:
        warnings.warn(
            f"no rerun viewer listens at {live_uri} (start one with `rerun --bind 127.0.0.1`); "
            + ("the trial goes to its file only" if path is not None else "the trial is not recorded"),
            RuntimeWarning,
            stacklevel=2,
        )
    if live_uri is not None and live:
        sinks.append(rr.GrpcSink(live_uri))
    if not sinks:
        return None
    tel = result.telemetry
    spec = result.spec
    period_s = 1.0 / spec.frequency_hz if spec.frequency_hz > 0 else 0.5
    app_id = application_id or case_application_id(case_name or spec.case_name)
    deflection_mm = _axis_bound(float(np.nanmax(np.abs(tel.spring_deflection_m), initial=0.0)) * 1e3)
    name = recording_name or default_recording_name(result, case_name)
    rec = rr.RecordingStream(
        app_id, recording_id=readable_id(f"{case_name or spec.case_name} · rep {spec.repetition}")
    )
    try:
        _set_sinks_with_layout(rec, sinks, app_id, geo, period_s, spec.amplitude_mm, deflection_mm)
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


# --------------------------------------------------------------------------------- blueprint

CURSOR_CYCLES_BEFORE, CURSOR_CYCLES_AFTER = 3.0, 1.0  # the window that follows the time cursor
CURRENT_SIGN = "+ pushes the slider forward, − pulls it back; the tables give mean |I|"


def _axis_bound(peak: float) -> float:
    """A symmetric axis bound for a signal of amplitude `peak`: the smallest of 1, 1.5, 2 × 10^k at
    or above 1.15 × peak. The viewer labels its y axis at powers of ten only, so a bound of 1 to 2
    of them keeps two labels in even a short plot (±0.9 mm autoscaled was labelled "0" alone)."""
    if not math.isfinite(peak) or peak <= 0:
        return 1.0
    x = 1.15 * peak
    k = math.floor(math.log10(x))
    return next(m * 10.0**e for e in (k, k + 1) for m in (1.0, 1.5, 2.0) if m * 10.0**e >= x * (1 - 1e-9))


def _nice_ceil(x: float) -> float:
    """The smallest of 1, 2, 2.5, 5 × 10^k at or above x (an axis end that reads well)."""
    if not math.isfinite(x) or x <= 0:
        return 1.0
    base = 10.0 ** math.floor(math.log10(x))
    return next(m * base for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * base >= x * (1 - 1e-9))


@dataclass(frozen=True, slots=True)
class _Window:
    """What a time series view shows along time: everything (the default), or the drive cycles
    around the time cursor, scrolling with it (the data queried, and the x axis drawn)."""

    title: str
    time_ranges: rrb.VisibleTimeRange | None = None
    axis_x: rrb.TimeAxis | None = None

    @classmethod
    def at_cursor(cls, period_s: float) -> _Window:
        start = rrb.TimeRangeBoundary.cursor_relative(seconds=-CURSOR_CYCLES_BEFORE * period_s)
        end = rrb.TimeRangeBoundary.cursor_relative(seconds=CURSOR_CYCLES_AFTER * period_s)
        return cls(
            f"{CURSOR_CYCLES_BEFORE + CURSOR_CYCLES_AFTER:g} cycles at the cursor",
            rrb.VisibleTimeRange(TIMELINE, start=start, end=end),
            rrb.TimeAxis(view_range=rrb.TimeRange(start=start, end=end)),
        )

    def plot(self, origin: str, name: str, axis_y: rrb.ScalarAxis | None = None) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            origin=origin,
            name=f"{name} — {self.title}",
            axis_y=axis_y,
            axis_x=self.axis_x,
            time_ranges=self.time_ranges,
        )


def default_blueprint(
    geometry: Geometry | None = None,
    *,
    period_s: float | None = None,
    amplitude_mm: float | None = None,
    deflection_mm: float | None = None,
) -> rrb.Blueprint:
    """The layout every trial's recording opens with.

    Left, in two tabs: the slider positions (commanded vs measured), the currents (their sign stated)
    and the spine's deflection over the few drive cycles around the time cursor, scrolling with it
    (the default tab), or over the whole trial; under them, always the whole trial, distance, crawl
    speed and foot slip, each on its own axes. Right: the robot's side view and the trial's summary.
    `period_s` (one drive cycle) sizes the cursor window, `amplitude_mm` the position axis, and
    `deflection_mm` the deflection axis (±); the speed axis runs from 0 to a round figure above
    2.5 × the stroke speed 4·A·f."""
    (x0, x1), (y0, y1) = (geometry or Geometry()).view_range_mm()
    period = period_s if period_s and period_s > 0 else 1.0 / 2.18
    amplitude = amplitude_mm if amplitude_mm and amplitude_mm > 0 else None
    pos_axis = rrb.ScalarAxis(range=(-1.3 * amplitude, 1.3 * amplitude)) if amplitude else None
    speed_axis = rrb.ScalarAxis(range=(0.0, _nice_ceil(10 * amplitude / period))) if amplitude else None
    deflection_axis = rrb.ScalarAxis(range=(-deflection_mm, deflection_mm)) if deflection_mm else None

    def motion(window: _Window) -> rrb.Vertical:
        return rrb.Vertical(
            window.plot("position_mm", "Slider position on its slide (mm), commanded vs measured", pos_axis),
            window.plot("current_a", f"Motor current (A; {CURRENT_SIGN})"),
            window.plot("deflection_mm", "Spine deflection, front minus rear (mm)", deflection_axis),
            row_shares=[3, 2, 2],
            name=window.title[0].upper() + window.title[1:],
        )

    left = rrb.Vertical(
        rrb.Tabs(motion(_Window.at_cursor(period)), motion(_Window("whole trial")), active_tab=0),
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="distance_mm", name="Distance (mm)"),
            rrb.TimeSeriesView(origin="speed_mm_s", name="Crawl speed (mm/s)", axis_y=speed_axis),
            rrb.TimeSeriesView(origin="slip_mm", name="Foot slip, cumulative (mm)"),
        ),
        row_shares=[5, 2],
    )
    side = rrb.Vertical(
        rrb.Spatial2DView(
            origin="scene",
            name="Robot, side view (mm)",
            visual_bounds=rrb.VisualBounds2D(x_range=[x0, x1], y_range=[y0, y1]),
        ),
        rrb.TextDocumentView(origin="trial", name="Trial"),
        row_shares=[2, 3],
    )
    # The panels stay: the recordings list says which trial is which, the time panel drives the cursor.
    return rrb.Blueprint(
        rrb.Horizontal(left, side, column_shares=[3, 2]),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
        auto_views=False,
    )


@functools.cache
def _trial_blueprint(
    geometry: Geometry, period_s: float, amplitude_mm: float, deflection_mm: float | None = None
) -> rrb.Blueprint:
    return default_blueprint(
        geometry, period_s=period_s, amplitude_mm=amplitude_mm, deflection_mm=deflection_mm
    )


@functools.cache
def _layout_chunks(
    app_id: str, geometry: Geometry, period_s: float, amplitude_mm: float, deflection_mm: float
) -> tuple[Chunk, ...]:
    """The trial layout as rerun chunks, made once per process: building a blueprint in Python
    costs about 5 ms, half what the rest of a recording does, while sending ready chunks costs 2."""
    with tempfile.TemporaryDirectory(prefix="crawler-layout-") as tmp:
        path = Path(tmp) / "layout.rbl"
        _trial_blueprint(geometry, period_s, amplitude_mm, deflection_mm).save(app_id, path)
        reader = RrdReader(path)
        (store,) = reader.blueprints()
        return tuple(reader.stream(store=store))


def _layout_storage(
    app_id: str, geometry: Geometry, period_s: float, amplitude_mm: float, deflection_mm: float
) -> Any:
    """The trial layout as the blueprint storage rerun's sinks take, from the ready chunks (rerun's
    bindings, as its own `set_sinks` builds it; None where those have changed)."""
    try:
        import rerun_bindings as bindings  # what rerun.bindings is

        stream = rr.RecordingStream._from_native(
            bindings.new_blueprint(
                application_id=app_id, make_default=False, make_thread_default=False, default_enabled=True
            )
        )
        for chunk in _layout_chunks(app_id, geometry, period_s, amplitude_mm, deflection_mm):
            stream.send_chunks(chunk)
        return stream.memory_recording().storage
    except (AttributeError, TypeError, ImportError):
        return None


def _set_sinks_with_layout(
    rec: rr.RecordingStream,
    sinks: Sequence[rr.FileSink | rr.GrpcSink],
    app_id: str,
    geometry: Geometry,
    period_s: float,
    amplitude_mm: float,
    deflection_mm: float = 1.0,
) -> None:
    """Attach `sinks` to `rec` with the trial layout as the default blueprint of `app_id`: the sinks
    write it before anything of the recording, so a viewer has the layout before it has any data
    to guess a layout for (sent after the data's first message instead, the viewer showed its own
    guess in about 1 launch in 10 of a campaign's files)."""
    storage = _layout_storage(app_id, geometry, period_s, amplitude_mm, deflection_mm)
    if storage is not None:
        try:
            import rerun_bindings as bindings

            bindings.set_sinks(list(sinks), default_blueprint=storage, recording=rec.to_native())
            return
        except (AttributeError, TypeError):
            pass
    rec.set_sinks(*sinks, default_blueprint=_trial_blueprint(geometry, period_s, amplitude_mm, deflection_mm))


# ------------------------------------------------------------------------- campaign overview

CAMPAIGN_APPLICATION_ID = "crawler campaign"  # its own layout: the viewer keeps one per application
CAMPAIGN_RRD = "campaign.rrd"
CASE_COLORS: tuple[Rgb, ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
CAMPAIGN_PATHS: dict[str, str] = {
    "crawl_time_s/<n>_<case>": "one bar per case, centred on its number n in the campaign: the mean "
    "crawl time of its completed repetitions (s; static bar chart)",
    "improvement_pct/<n>_<case>": "one bar per case, centred on its number n: its improvement over "
    "rigid as the results table gives it (%; static bar chart)",
    "distance_mm/<n>_<case>/rep<r>": "distance against time of every recorded trial, read back from its own "
    "recording; the colour is the case's (mm, on trial_time)",
    "cases": "the case table (number, name, repetitions, mean and interval, improvement, the paper's "
    "figures) and which colour is which case (static Markdown)",
}
"""The entity paths of a campaign's overview recording (`record_campaign_overview`)."""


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


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "_", text).strip("_") or "case"


def record_campaign_overview(
    folder: Path, rows: Sequence[dict[str, Any]], campaign: dict[str, Any] | None = None
) -> Path | None:
    """Write `folder/campaign.rrd`: one recording that compares the trials of a campaign — crawl
    time per case, distance against time for every trial (read back from each trial's recording,
    the `rrd` column of `rows`), and the case table — with its own layout. `rows` are the results
    store's rows, `campaign` its campaign.json. Returns the path, or None (nothing written) when
    fewer than two trials have a recording. Call it when a campaign ends (or stops): it never
    raises, so that it cannot hide why a campaign stopped; a failure is a RuntimeWarning."""
    try:
        return _write_overview(Path(folder), rows, campaign)
    except Exception as exc:  # a damaged trial recording, a full disk: the results are intact
        warnings.warn(f"{folder}: the campaign overview was not written: {exc}", RuntimeWarning, stacklevel=2)
        return None


def _write_overview(
    folder: Path, rows: Sequence[dict[str, Any]], campaign: dict[str, Any] | None
) -> Path | None:
    recorded = [r for r in rows if r.get("rrd") and (folder / str(r["rrd"])).is_file()]
    if len(recorded) < 2:
        return None
    campaign = campaign or {}
    order = [str(c["name"]) for c in campaign.get("cases") or []]
    order += [n for n in dict.fromkeys(str(r["case_name"]) for r in rows) if n not in order]
    number = {name: i + 1 for i, name in enumerate(order)}
    color = {name: CASE_COLORS[i % len(CASE_COLORS)] for i, name in enumerate(order)}
    slugs: dict[str, str] = {}
    for name in order:  # numbered: the bars' x, and distinct even where two names slug alike
        slugs[name] = f"{number[name]}_{_slug(name)}"
    cases = {str(e["name"]): e for e in _case_table(rows, campaign)}

    path = folder / CAMPAIGN_RRD
    title = str(campaign.get("name") or folder.name)
    rec = rr.RecordingStream(CAMPAIGN_APPLICATION_ID, recording_id=readable_id(f"{title} overview"))
    try:
        rec.set_sinks(rr.FileSink(path), default_blueprint=campaign_blueprint())  # the layout first
        rec.send_recording_name(f"{title} · {len(rows)} trials · overview")
        for name in order:  # a bar centred on the case's number
            e = cases.get(name, {})
            for root, value in (
                ("crawl_time_s", e.get("mean_time_s")),
                ("improvement_pct", e.get("improvement_pct")),
            ):
                if value is not None:
                    bar = rr.BarChart([value], abscissa=[number[name] - 0.4], widths=[0.8], color=color[name])
                    rec.log(f"{root}/{slugs[name]}", bar, static=True)
        for r in recorded:
            name = str(r["case_name"])
            t_s, dist = read_series(folder / str(r["rrd"]), "distance_mm")
            if not len(t_s):
                continue
            entity = f"distance_mm/{slugs[name]}/rep{int(r['repetition'])}"
            rec.log(
                entity,
                rr.SeriesLines(names=f"{name} · rep {int(r['repetition'])}", colors=color[name], widths=1.5),
                static=True,
            )
            rec.send_columns(
                entity,
                indexes=[rr.TimeColumn(TIMELINE, duration=t_s)],
                columns=rr.Scalars.columns(scalars=dist[:, 0]),
            )
        text = _cases_markdown(rows, campaign, [cases[n] for n in order if n in cases], color)
        rec.log("cases", rr.TextDocument(text, media_type="text/markdown"), static=True)
    finally:
        rec.disconnect()
    return path


def _case_table(rows: Sequence[dict[str, Any]], campaign: dict[str, Any]) -> list[dict[str, Any]]:
    from trials.report import case_table  # the results table's own figures (it imports scipy)

    return case_table(rows, campaign)


def _cases_markdown(
    rows: Sequence[dict[str, Any]],
    campaign: dict[str, Any],
    entries: Sequence[dict[str, Any]],
    color: dict[str, Rgb],
) -> str:
    def num(x: Any, spec: str = ".2f") -> str:
        return "—" if x is None or not math.isfinite(float(x)) else format(float(x), spec)

    def interval(pair: Sequence[Any]) -> str:
        lo, hi = pair
        return "—" if lo is None or hi is None else f"{num(lo)} to {num(hi)}"

    lines = [
        f"# {campaign.get('name') or 'campaign'}: {len(rows)} trials on {campaign.get('device', '?')}",
        "",
        "Bars: each case's mean crawl time, and its improvement over rigid, at the case's number (#). "
        "Lines: distance against time of every trial, in its case's colour; a line ends when its trial "
        "does.",
        "",
        "| # | case | colour | n | mean ± sd (s) | 95 % CI (s) | improvement (%) | 95 % CI (%) "
        "| paper (s) | status |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, e in enumerate(entries):
        name = str(e["name"])
        r, g, b = color[name]
        lines.append(
            f"| {i + 1} | {name} | #{r:02x}{g:02x}{b:02x} | {e['n']} | "
            f"{num(e['mean_time_s'])} ± {num(e['sd_time_s'])} | {interval(e['ci_time_s'])} | "
            f"{num(e['improvement_pct'])} | {interval(e['improvement_ci_pct'])} | "
            f"{num(e.get('paper_time_s'))} | {e['status']} |"
        )
    return "\n".join(lines) + "\n"


def campaign_blueprint() -> rrb.Blueprint:
    """The layout of a campaign's overview: crawl time per case and the case table above, distance
    against time of every trial below, on the trial_time timeline."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.BarChartView(
                        origin="crawl_time_s",
                        name="Mean crawl time (s) per case #",
                        plot_legend=rrb.PlotLegend(visible=False),  # the case table says which # is which
                    ),
                    rrb.BarChartView(
                        origin="improvement_pct",
                        name="Improvement over rigid (%) per case #",
                        plot_legend=rrb.PlotLegend(visible=False),
                    ),
                ),
                rrb.TextDocumentView(origin="cases", name="Cases"),
                column_shares=[2, 3],
            ),
            rrb.TimeSeriesView(origin="distance_mm", name="Distance (mm) against time, every trial"),
            row_shares=[2, 3],
        ),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


# -------------------------------------------------------------------------------------- view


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
