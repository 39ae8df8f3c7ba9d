"""The floor of the 2D model: a slope, and a height profile along it (steps, bumps, or a file).

The scene is built in the slope's own frame: x runs along the incline (the direction of travel) and
y is normal to it, and the slope enters by tilting gravity. The profile is a polyline of heights over
that x; beyond its ends the floor is flat. The course starts where the rear body's centre stands at
reset (x = 0).
"""

from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.params import SimParamError, SimParams

__all__ = ["BUMP_SEGMENTS", "FLOOR_END_M", "FLOOR_START_M", "Terrain", "load_terrain"]

FLOOR_START_M = -2.0  # the floor begins behind the robot ...
FLOOR_END_M = 60.0  # ... and ends beyond the longest course a 60 s trial can cover
BUMP_SEGMENTS = 16  # straight pieces per raised-cosine bump: < 1 % of its height between vertices


@dataclass(frozen=True, slots=True)
class Terrain:
    """A floor profile: heights ``y_m`` at increasing positions ``x_m`` (m), on an incline of `slope_deg`."""

    x_m: tuple[float, ...] = ()
    y_m: tuple[float, ...] = ()
    slope_deg: float = 0.0

    def __post_init__(self) -> None:
        if len(self.x_m) != len(self.y_m):
            raise SimParamError(f"terrain: {len(self.x_m)} x values but {len(self.y_m)} heights")
        if any(b < a for a, b in zip(self.x_m, self.x_m[1:], strict=False)):
            raise SimParamError("terrain: x must not decrease along the profile")
        if not all(math.isfinite(v) for v in (*self.x_m, *self.y_m, self.slope_deg)):
            raise SimParamError("terrain: every value must be a finite number")
        if not -45.0 <= self.slope_deg <= 45.0:
            raise SimParamError(f"terrain: slope {self.slope_deg}° is outside [-45, 45]")

    @staticmethod
    def from_params(p: SimParams) -> Terrain:
        """The course the parameters describe: `slope_deg`, then a staircase and/or a row of bumps."""
        xs: list[float] = []
        ys: list[float] = []
        events: list[tuple[float, str]] = []
        if p.step_height_m != 0.0:
            events += [(p.step_x_m + k * p.step_pitch_m, "step") for k in range(p.step_count)]
        if p.bump_height_m != 0.0:
            events += [(p.bump_x_m + k * p.bump_pitch_m, "bump") for k in range(p.bump_count)]
        level = 0.0
        for x0, kind in sorted(events):
            if xs and x0 < xs[-1]:
                raise SimParamError(f"terrain: the {kind} at x = {x0:g} m overlaps the one before it")
            if kind == "step":
                xs += [x0, x0]
                ys += [level, level + p.step_height_m]
                level += p.step_height_m
            else:
                u = np.linspace(0.0, 1.0, BUMP_SEGMENTS + 1)
                xs += (x0 + u * p.bump_length_m).tolist()
                ys += (level + p.bump_height_m * 0.5 * (1.0 - np.cos(2.0 * math.pi * u))).tolist()
        return Terrain(tuple(xs), tuple(ys), p.slope_deg)

    def with_slope(self, slope_deg: float) -> Terrain:
        return Terrain(self.x_m, self.y_m, slope_deg)

    def polyline(self) -> list[tuple[float, float]]:
        """The floor's vertices from `FLOOR_START_M` to `FLOOR_END_M` (flat beyond the profile)."""
        if not self.x_m:
            return [(FLOOR_START_M, 0.0), (FLOOR_END_M, 0.0)]
        pts = [(FLOOR_START_M, self.y_m[0])] if self.x_m[0] > FLOOR_START_M else []
        pts += list(zip(self.x_m, self.y_m, strict=True))
        if self.x_m[-1] < FLOOR_END_M:
            pts.append((FLOOR_END_M, self.y_m[-1]))
        # drop repeated vertices (a zero-length segment is no floor)
        out = [pts[0]]
        for q in pts[1:]:
            if q != out[-1]:
                out.append(q)
        return out

    def height_at(self, x_m: np.typing.ArrayLike) -> np.typing.NDArray[np.float64]:
        """Floor height at `x_m` (the upper side of a vertical step)."""
        pts = np.array(self.polyline())
        # np.interp takes the later of two vertices at the same x: the top of a rising step
        out: np.typing.NDArray[np.float64] = np.interp(
            np.asarray(x_m, dtype=np.float64), pts[:, 0], pts[:, 1]
        )
        return out

    @property
    def flat(self) -> bool:
        return not any(self.y_m)


def load_terrain(path: str | Path, slope_deg: float = 0.0) -> Terrain:
    """A profile from a file: CSV rows ``x_m,y_m`` (a header row is allowed), or TOML ``x_m = [...]``
    and ``y_m = [...]`` (with an optional ``slope_deg``)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SimParamError(f"{path}: {exc.strerror or exc}") from exc
    if path.suffix.lower() == ".toml":
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise SimParamError(f"{path}: {exc}") from exc
        table = doc.get("terrain", doc)
        try:
            xs = tuple(float(v) for v in table["x_m"])
            ys = tuple(float(v) for v in table["y_m"])
            slope = float(table.get("slope_deg", slope_deg))
        except (KeyError, TypeError, ValueError) as exc:
            raise SimParamError(f"{path}: expected numeric arrays x_m and y_m ({exc})") from exc
        return Terrain(xs, ys, slope)
    xs_l: list[float] = []
    ys_l: list[float] = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or row[0].lstrip().startswith("#"):
            continue
        try:
            x, y = (float(v) for v in row[:2])
        except ValueError:
            if lineno == 1:
                continue  # a header
            raise SimParamError(f"{path}:{lineno}: expected two numbers x_m,y_m, got {row!r}") from None
        xs_l.append(x)
        ys_l.append(y)
    return Terrain(tuple(xs_l), tuple(ys_l), slope_deg)
