"""The scaling study's fit: P1(N) = c + a N^(-b) with c >= 0 and b > 0, by least squares on P1, and its bootstrap.

numpy only: for each b on a fine log-spaced grid, (c, a) is the closed-form linear least-squares solution (with c
clamped to 0 where the free solution is negative, then a refitted through the origin), and the b with the least
squared error wins. The bootstrap resamples the points (with replacement) and, within each drawn point, its seeds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

B_GRID = np.geomspace(0.005, 5.0, 2000)
"""The exponents b tried (log-spaced: neighbours differ by 0.35 %); a best b at either end is flagged."""
MIN_POINTS = 3
"""Distinct N a fit needs: three parameters."""
TESTED_POINTS = 4
"""Distinct N below which a fit passes through its points and cannot show that the form is wrong."""
RESAMPLES = 2000
"""Bootstrap resamples (the protocol asks for at least 1,000)."""
LEVEL = 0.90
"""Width of the reported intervals: the 5th to the 95th percentile of the resamples."""
POOR_FIT_RMS = 0.10
"""A fit whose point means sit further from it than this (root mean square, as a fraction of their mean P1) is poor."""
STEEP_FALL = 0.10
"""P1 still falling by more than this fraction per doubling of N between the last two points: the floor is unreliable."""
BAND_POINTS = 60
"""N values along the plotted band, log-spaced (each point's own N is added to them)."""


@dataclass(frozen=True)
class PowerLaw:
    """P1(N) = c + a N^(-b), with a held as a_ref = a x_ref^(-b) so that large N and b never overflow."""

    c: float
    b: float
    a_ref: float
    """The fall above the floor at N = x_ref: P1(x_ref) - c."""
    x_ref: float
    """The smallest N fitted."""
    sse: float
    """Sum of squared residuals over the readings."""

    @property
    def a(self) -> float:
        """a in P1 = c + a N^(-b) (N in the axis's own units)."""
        return self.a_ref * self.x_ref ** self.b

    def __call__(self, n) -> np.ndarray:
        return self.c + self.a_ref * (np.asarray(n, dtype=float) / self.x_ref) ** -self.b

    def log_slope(self, n: float) -> float:
        """d log P1 / d log N at n."""
        fall = self.a_ref * (n / self.x_ref) ** -self.b
        return float(-self.b * fall / (self.c + fall))


def fit_power_law(x, y) -> PowerLaw:
    """The least-squares P1(N) = c + a N^(-b) (c >= 0, b > 0) through readings (x[i], y[i]); x may repeat (seeds).
    Raises ValueError with fewer than MIN_POINTS distinct x, or with an x <= 0 or a non-finite value."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)  # [R], [R]
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"x and y: need two 1-d arrays of one length, got shapes {x.shape} and {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(x > 0)):
        raise ValueError("x and y: every N must be > 0 and every reading finite")
    if len(np.unique(x)) < MIN_POINTS:
        raise ValueError(f"x: {len(np.unique(x))} distinct N; a fit of three parameters needs {MIN_POINTS}")
    x_ref = float(x.min())
    z = (x / x_ref)[None, :] ** -B_GRID[:, None]  # [K, R], in (0, 1]
    zm, ym = z.mean(1, keepdims=True), y.mean()  # [K, 1], scalar
    szz = ((z - zm) ** 2).sum(1)  # [K]
    a = ((z - zm) * (y - ym)).sum(1) / szz  # [K]
    c = ym - a * zm[:, 0]  # [K]
    clamp = c < 0  # the floor cannot be negative: there the best fit with c = 0 is a line through the origin in z
    a = np.where(clamp, (z * y).sum(1) / (z * z).sum(1), a)
    c = np.where(clamp, 0.0, c)
    sse = ((c[:, None] + a[:, None] * z - y) ** 2).sum(1)  # [K]
    k = int(np.argmin(sse))
    return PowerLaw(float(c[k]), float(B_GRID[k]), float(a[k]), x_ref, float(sse[k]))


def quantiles(values) -> dict | None:
    """Median and the LEVEL interval of values (None when there are none)."""
    values = np.asarray(values, dtype=float)
    if not values.size:
        return None
    lo, med, hi = np.quantile(values, [(1 - LEVEL) / 2, 0.5, (1 + LEVEL) / 2])
    return {"median": float(med), "lo": float(lo), "hi": float(hi)}


@dataclass
class FitReport:
    """One cell's fit on one axis, its bootstrap and what the data can carry."""

    fit: PowerLaw
    n_points: int
    n_readings: int
    c: dict
    """Median and interval of the floor over the resamples."""
    b: dict
    target: float | None
    """The N the fit is extrapolated to (None: no extrapolation on this axis)."""
    p1_target: dict | None
    """P1 at the target: the fit's own value ("fit") with the resamples' median and interval."""
    resamples: int
    skipped: int
    """Resamples left out: fewer than MIN_POINTS distinct N were drawn."""
    fitted_decades: float
    extrapolated_decades: float | None
    rms: float
    """Root mean square of the point means' residuals as a fraction of their mean P1."""
    last_fall_per_doubling: float | None
    band: dict = field(default_factory=dict)
    """N and the interval of the resampled curves there, for the plot."""
    flags: list[str] = field(default_factory=list)

    @property
    def quotable(self) -> bool:
        """Whether the report may quote the floor and the extrapolated P1: a fit that is good, not still falling
        steeply at its last point (its floor would be a guess, and so would a P1 decades further on, which sits
        near the floor), and whose interval sits on one side of the verdict line."""
        return not any(f.startswith(("poor fit", "too few", "b at the edge", "interval spans", "P1 rises",
                                     "still falling")) for f in self.flags)

    def as_dict(self) -> dict:
        f = self.fit
        return {"c": f.c, "a": f.a, "b": f.b, "x_ref": f.x_ref, "sse": f.sse, "n_points": self.n_points,
                "n_readings": self.n_readings, "c_interval": self.c, "b_interval": self.b, "target": self.target,
                "P1_target": self.p1_target, "resamples": self.resamples, "skipped_resamples": self.skipped,
                "fitted_decades": self.fitted_decades, "extrapolated_decades": self.extrapolated_decades,
                "relative_rms": self.rms, "last_fall_per_doubling": self.last_fall_per_doubling,
                "flags": self.flags, "quotable": self.quotable, "band": self.band, "level": LEVEL}


def fit_points(points: list[tuple[float, list[float]]], verdict_line: float | None = None,
               target: float | None = None, resamples: int = RESAMPLES, seed: int = 0) -> FitReport | None:
    """Fit every (N, readings over seeds) point and bootstrap it (seeded); None when fewer than MIN_POINTS points
    have readings. verdict_line: the learns/fails P1 (0.9 x the constant predictor's); target: the N to extrapolate to."""
    points = sorted((float(n), [float(v) for v in vals]) for n, vals in points if vals)
    if len({n for n, _ in points}) < MIN_POINTS:
        return None
    xs = np.concatenate([[n] * len(v) for n, v in points])  # [R]
    ys = np.concatenate([v for _, v in points])  # [R]
    fit = fit_power_law(xs, ys)
    n_max, n_min = points[-1][0], points[0][0]
    # every point's own N is on the grid: a band cut at the last point (a fit not extrapolated) ends at it, not a
    # grid step short of it
    grid = np.union1d(np.geomspace(n_min, max(n_max, target or n_max), BAND_POINTS), [n for n, _ in points])  # [G]
    rng = np.random.default_rng(seed)
    cs, bs, at_target, curves, skipped = [], [], [], [], 0
    for _ in range(resamples):
        drawn = rng.integers(0, len(points), len(points))
        if len({points[i][0] for i in drawn}) < MIN_POINTS:
            skipped += 1
            continue
        rx, ry = [], []
        for i in drawn:
            n, vals = points[i]
            ry.append(rng.choice(vals, size=len(vals)))  # the point's seeds, with replacement
            rx.append(np.full(len(vals), n))
        f = fit_power_law(np.concatenate(rx), np.concatenate(ry))
        cs.append(f.c)
        bs.append(f.b)
        curves.append(f(grid))
        if target is not None:
            at_target.append(float(f(target)))
    band = {}
    if curves:
        lo, hi = np.quantile(np.stack(curves), [(1 - LEVEL) / 2, (1 + LEVEL) / 2], axis=0)  # [G], [G]
        band = {"N": grid.tolist(), "lo": lo.tolist(), "hi": hi.tolist()}
    means = np.array([np.mean(v) for _, v in points])  # [P]
    rms = float(np.sqrt(np.mean((fit([n for n, _ in points]) - means) ** 2)) / np.mean(means))
    (n1, v1), (n2, v2) = points[-2], points[-1]
    fall = (np.mean(v1) - np.mean(v2)) / np.mean(v1) / math.log2(n2 / n1)
    p1_target = None
    if target is not None:
        p1_target = {"fit": float(fit(target)), **(quantiles(at_target) or {})}
    report = FitReport(fit, len(points), len(xs), quantiles(cs), quantiles(bs), target, p1_target, resamples,
                       skipped, math.log10(n_max / n_min),
                       math.log10(target / n_max) if target is not None else None, rms, float(fall), band)
    report.flags = fit_flags(report, verdict_line)
    return report


def fit_flags(r: FitReport, verdict_line: float | None) -> list[str]:
    """What the data cannot carry, one phrase each (the report prints them beside the fit)."""
    flags = []
    if r.n_points < TESTED_POINTS:
        flags.append(f"too few points ({r.n_points}) to test the form: a three-parameter law needs {TESTED_POINTS} "
                     f"or more")
    if r.rms > POOR_FIT_RMS:
        flags.append(f"poor fit: the point means sit {100 * r.rms:.0f} % (rms) from it")
    if r.fit.b in (float(B_GRID[0]), float(B_GRID[-1])):
        flags.append(f"b at the edge of its range ({r.fit.b:g}): the data do not fix the exponent")
    if r.fit.a_ref < 0:
        flags.append("P1 rises with N (a < 0): the law's floor is a ceiling here")
    if r.c is None:
        flags.append("too few points in every resample: no interval")
    p = r.p1_target
    if verdict_line is not None and p and "lo" in p and p["lo"] <= verdict_line <= p["hi"]:
        flags.append(f"interval spans the verdict line ({verdict_line:.1f} = 0.9 x constant P1)")
    if r.last_fall_per_doubling is not None and r.last_fall_per_doubling > STEEP_FALL:
        flags.append(f"still falling steeply at the last point ({100 * r.last_fall_per_doubling:.0f} % per doubling): "
                     f"the floor is unreliable")
    return flags
