"""The rerun recording of a seek-phase run: the phase commanded and its centre against time beside
the paper's 180° and the settled phase, the speed measured at each level, the gradient and step of
each iteration, distance, and the sliders, on the run's clock (`trials.layout.TIMELINE`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from trials.layout import TIMELINE
from trials.recording import open_sinks, readable_id
from trials.seek import SeekRun

__all__ = ["APPLICATION_ID", "record_seek", "seek_blueprint"]

APPLICATION_ID = "crawler_seek_phase"  # its own layout: the viewer keeps one per application
PAPER_PHASE_DEG = 180.0


def seek_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="phase_deg", name="Phase (°): commanded, centre, paper, settled"),
                rrb.TextDocumentView(origin="summary", name="Seek"),
                column_shares=[3, 2],
            ),
            rrb.TimeSeriesView(origin="speed_mm_s", name="Speed (mm/s) measured at each level"),
            rrb.TimeSeriesView(origin="gradient_mm_s_per_deg", name="Gradient (mm/s per °) each iteration"),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="distance_mm", name="Distance (mm)"),
                rrb.TimeSeriesView(origin="slider_mm", name="Sliders (mm)"),
            ),
            row_shares=[3, 2, 2, 2],
        ),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


def _series(
    rec: rr.RecordingStream, entity: str, name: str, t_s: np.ndarray, y: np.ndarray, **style: object
) -> None:
    if not len(t_s):
        return
    rec.log(entity, rr.SeriesLines(names=name, **style), static=True)  # type: ignore[arg-type]
    rec.send_columns(
        entity, indexes=[rr.TimeColumn(TIMELINE, duration=t_s)], columns=rr.Scalars.columns(scalars=y)
    )


def _points(rec: rr.RecordingStream, entity: str, name: str, t_s: np.ndarray, y: np.ndarray) -> None:
    if not len(t_s):
        return
    rec.log(entity, rr.SeriesPoints(names=name, marker_sizes=4.0), static=True)
    rec.send_columns(
        entity, indexes=[rr.TimeColumn(TIMELINE, duration=t_s)], columns=rr.Scalars.columns(scalars=y)
    )


def summary_markdown(run: SeekRun) -> str:
    o = run.outcome
    s = run.settings
    ci = "—" if o.ci_deg is None else f"{o.ci_deg[0]:.1f}° to {o.ci_deg[1]:.1f}°"
    lines = [
        f"# seek-phase: {run.spec.case_name}, {o.status}",
        "",
        f"- settled phase: **{o.phase_deg:.1f}°** (95 % interval {ci}); the paper's: 180°"
        if o.status == "settled"
        else f"- no settled phase: {o.reason}",
        f"- speed there: {o.speed_mm_s:.2f} mm/s" if math.isfinite(o.speed_mm_s) else "- speed: —",
        f"- {len(run.seeker.iterations)} iterations, {len(run.seeker.levels)} levels, "
        f"{run.cycles:.0f} drive cycles, {run.duration_s:.1f} s of crawl, {run.distance_mm:.0f} mm",
        f"- dither {s.dither_deg:g}° down to {s.dither_min_deg:g}°, {s.settle_cycles} cycles settling and "
        f"{s.hold_cycles} held per level, from {s.start_deg:g}°",
        f"- drive {run.spec.frequency_hz:g} Hz, {run.spec.amplitude_mm:g} mm; "
        f"device {run.device.get('uri', '?')}",
    ]
    return "\n".join(lines) + "\n"


def record_seek(run: SeekRun, path: Path | None, *, live_uri: str | None = None) -> Path | None:
    """Write the run's recording to `path` and/or stream it to a viewer at `live_uri` (one that is
    not listening is warned about and skipped). Returns `path`, or None if nothing was recorded."""
    sinks = open_sinks(path, live_uri, "run")
    if not sinks:
        return None
    rec = rr.RecordingStream(
        APPLICATION_ID, recording_id=readable_id(f"seek {run.spec.case_name} {run.settings.start_deg:g}")
    )
    try:
        rec.set_sinks(*sinks, default_blueprint=seek_blueprint())
        rec.send_recording_name(
            f"seek-phase · {run.spec.case_name} · from {run.settings.start_deg:g}° · {run.outcome.status}"
        )
        levels = run.seeker.levels
        its = run.seeker.iterations
        end = run.duration_s
        # the phase held: a step line through each level's hold (its settling cycles come before it)
        if levels:
            t = np.array([x for lv in levels for x in (lv.start_s, lv.end_s)])
            held = np.array([lv.phase_deg % 360.0 for lv in levels for _ in range(2)])
            _series(rec, "phase_deg/commanded", "phase held", t, held, widths=2.0)
            centre = np.array([lv.centre_deg % 360.0 for lv in levels for _ in range(2)])
            _series(rec, "phase_deg/centre", "centre (estimate)", t, centre, widths=2.0)
            _points(
                rec,
                "speed_mm_s/level",
                "speed at each level",
                np.array([lv.end_s for lv in levels]),
                np.array([lv.speed_mm_s for lv in levels]),
            )
        ends = np.array([0.0, max(end, 1e-3)])
        _series(rec, "phase_deg/paper", "paper 180°", ends, np.full(2, PAPER_PHASE_DEG), widths=1.0)
        if run.outcome.status == "settled":
            _series(rec, "phase_deg/settled", "settled", ends, np.full(2, run.outcome.phase_deg), widths=1.0)
        if its:
            t_it = np.array([it.end_s for it in its])
            _points(
                rec, "gradient_mm_s_per_deg/gradient", "gradient", t_it, np.array([it.gradient for it in its])
            )
            _points(
                rec,
                "phase_deg/step",
                "centre after each step",
                t_it,
                np.array([(it.centre_deg + it.step_deg) % 360.0 for it in its]),
            )
        tel = run.telemetry
        if len(tel):
            _series(rec, "distance_mm", "distance", tel.time_s, np.nan_to_num(tel.distance_m) * 1e3)
            for i, who in enumerate(("rear", "front")[: tel.position_m.shape[1]]):
                _series(rec, f"slider_mm/{who}", who, tel.time_s, tel.position_m[:, i] * 1e3)
        rec.log("summary", rr.TextDocument(summary_markdown(run), media_type="text/markdown"), static=True)
    finally:
        rec.disconnect()
    return path
