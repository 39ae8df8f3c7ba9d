"""A campaign's overview recording, `campaign.rrd`: one recording that compares the trials of a
campaign (crawl time per case, distance against time of every trial read back from its own
recording, the case table), under an application of its own because the viewer keeps one layout
per application (`trials.layout.campaign_blueprint`).
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rerun as rr

from trials.layout import TIMELINE, campaign_blueprint
from trials.recording import Rgb, read_series, readable_id

__all__ = ["CAMPAIGN_APPLICATION_ID", "CAMPAIGN_PATHS", "CAMPAIGN_RRD", "record_campaign_overview"]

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
