"""The layouts recordings open with in the rerun viewer (blueprints): a trial's (`default_blueprint`)
and a campaign overview's (`campaign_blueprint`), the geometry the robot is drawn with, and the
timeline they share. A trial's layout goes into its file before any data (`set_sinks_with_layout`),
built once per process: a blueprint costs about 5 ms to build in Python.
"""

from __future__ import annotations

import functools
import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import Chunk, RrdReader

__all__ = [
    "CURRENT_SIGN",
    "TIMELINE",
    "Geometry",
    "axis_bound",
    "campaign_blueprint",
    "default_blueprint",
    "set_sinks_with_layout",
]

TIMELINE = "trial_time"  # a duration timeline: seconds since the trial's start, on the robot's clock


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


CURSOR_CYCLES_BEFORE, CURSOR_CYCLES_AFTER = 3.0, 1.0  # the window that follows the time cursor
CURRENT_SIGN = "+ pushes the slider forward, − pulls it back; the tables give mean |I|"


def axis_bound(peak: float) -> float:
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


def set_sinks_with_layout(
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
