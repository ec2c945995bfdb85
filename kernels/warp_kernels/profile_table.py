"""The exact 8-bit lookup of the ball profile: host tables (profile_tables) and the device lookup (profile_level).

A pixel reached by one ball only, whose colour channels are each exactly 0 or 1, stores in every lit channel
    level(q) = floor(255 * exp(-(q^2)^2) + 0.5),   q = d^2 / r^2  (the float64 arithmetic of the exp path)
and the ball is "seen" there (mask) while exp(-(q^2)^2) >= 1/510. Both are monotone step functions of the float64 q,
so they are decided by comparing q with thresholds: the smallest q at which the level drops below v (v = 1..255) and
the smallest q at which the term drops below 1/510. The thresholds are found on the host by bisection over the
float64 numbers with the same libm exp (math.exp; Warp's CPU exp is the same function), and tabulated on a grid of
cells of width 1/LUT_CELLS_PER_UNIT (a power of two, so q * scale is exact) holding at most one threshold each.
On CUDA the table still gives the libm result, so lone-ball pixels come out the same on every device; only pixels
left on the exp path use the device's exp.
"""

from __future__ import annotations

import functools
import math
import struct

import warp as wp

from ..simb_errors import SimbError

wp.set_module_options({"enable_backward": False})

LUT_CELLS_PER_UNIT = 512
"""Cells per unit of q; the steepest part of the profile drops one level per ~1/388 in q, so one threshold a cell."""

VISIBLE_TERM = 1.0 / 510.0
"""A ball is seen at a pixel (ball mask) while its own term is at least this: half an 8-bit step."""


def _profile(q: float) -> float:
    q2 = q * q
    return math.exp(-(q2 * q2))


def profile_level_exact(q: float) -> int:
    """The 8-bit level of the exp path at q (host reference of profile_level)."""
    return math.floor(_profile(q) * 255.0 + 0.5)


def _first_true(pred, lo: float, hi: float) -> float:
    """The smallest float64 in (lo, hi] where the monotone predicate holds (pred(lo) false, pred(hi) true)."""
    a = struct.unpack("<q", struct.pack("<d", lo))[0]
    b = struct.unpack("<q", struct.pack("<d", hi))[0]
    assert not pred(lo) and pred(hi)
    while b - a > 1:
        m = (a + b) // 2
        if pred(struct.unpack("<d", struct.pack("<q", m))[0]):
            b = m
        else:
            a = m
    return struct.unpack("<d", struct.pack("<q", b))[0]


@functools.lru_cache(maxsize=None)
def profile_tables(cells_per_unit: int = LUT_CELLS_PER_UNIT) -> dict:
    """Host tables of profile_level.

    `cells`: per cell c (q in [c, c + 1) / cells_per_unit) a pair (threshold, level): the level at the cell's start,
    which holds for q below the threshold, one less from the threshold on (+inf where the level does not change in
    the cell; the last cell lies wholly past the last threshold, at level 0). `q_visible`: the smallest q whose term is
    below VISIBLE_TERM; `q_zero`: the smallest q at level 0. Python floats (float64).
    """
    drops = [_first_true(lambda q, v=v: profile_level_exact(q) < v, 0.0, 4.0) for v in range(1, 256)]
    q_visible = _first_true(lambda q: _profile(q) < VISIBLE_TERM, 0.0, 4.0)
    if len(set(drops)) != len(drops):
        raise SimbError(f"cells_per_unit={cells_per_unit}: the level drops by more than one at a single q; "
                        "the table needs distinct thresholds")
    scale = float(cells_per_unit)
    n = int(drops[0] * scale) + 2
    cells = [[math.inf, float(profile_level_exact(c / scale))] for c in range(n)]
    for t in drops:
        c = int(t * scale)
        if t == c / scale:
            continue  # the drop happens at the cell's start: already in its level
        if cells[c][0] != math.inf:
            raise SimbError(f"cells_per_unit={cells_per_unit}: two level thresholds in cell {c}; "
                            "use a larger power of two")
        cells[c][0] = t
        if profile_level_exact(t) != cells[c][1] - 1:
            raise SimbError(f"cells_per_unit={cells_per_unit}: the level of cell {c} does not drop by one at its "
                            "threshold; use a larger power of two")
    return {"scale": scale, "cells": [tuple(x) for x in cells], "q_visible": q_visible, "q_zero": drops[0]}


@wp.func
def profile_level(q: wp.float64, lut_scale: wp.float64, lut: wp.array(dtype=wp.vec2d)) -> wp.int32:
    """floor(255 * exp(-(q^2)^2) + 0.5) for q >= 0, bit for bit as the exp path computes it, by table lookup."""
    cell = lut[wp.int32(wp.min(q * lut_scale, wp.float64(lut.shape[0] - 1)))]
    level = wp.int32(cell[1])
    # A select, not a branch: which side of the threshold q falls on is unpredictable.
    return wp.where(q < cell[0], level, level - 1)
