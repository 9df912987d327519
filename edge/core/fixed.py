"""Fixed-point decimal text from arrays in a few numpy calls: ``'%.<d>f'`` for many numbers.

A ``Layout`` is a line pattern of literal bytes, numbers (``Num``: decimals and the most
integer digits) and single variable characters (``Char``). ``render`` writes R rows of it at
once: every number's cells (sign, integer digits, point, decimals) sit at fixed columns of an
R × L byte matrix, filled from integer digit arithmetic, and a mask drops the unused sign and
leading-zero cells. The text is Python's ``f"{x:.{d}f}"`` except that a number that rounds to zero
has no sign (never ``-0.000000``: the sign of rounding noise means nothing) and that rounding is
of ``x·10^d`` as computed in floating point (a different last digit only for values within
~1e-10 of a rounding tie). Python's own formatting costs
~0.2 µs a number; this costs a few µs a call plus a few ns a number.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Arr = npt.NDArray[np.float64]
Idx = npt.NDArray[np.intp]


@dataclass(frozen=True)
class Num:
    """A number: ``decimals`` after the point, at most ``width`` digits before it."""

    decimals: int
    width: int = 1


@dataclass(frozen=True)
class Char:
    """One variable byte."""


@dataclass(frozen=True, eq=False)
class Layout:
    """A compiled pattern: F numbers and H characters a row (see ``layout``)."""

    template: npt.NDArray[np.uint8]  # (L,) the literal bytes, '-', '.', and '0' in digit cells
    keep: npt.NDArray[np.bool_]  # (L,) cells always written
    scale: Arr  # (F,) 10^decimals
    limit: Arr  # (F,) the first rounded value that no longer fits
    digit_col: Idx  # (D,) every digit cell: its column, and its number · P + place
    digit_at: Idx
    places: Arr  # (P,) 10^place, P the most places of any number
    lead_col: Idx  # (Z,) integer digits above the units: kept iff the number reaches them
    lead_num: Idx
    lead_pow: Arr
    sign_col: Idx  # (F,)
    char_col: Idx  # (H,)


def layout(parts: Sequence[bytes | Num | Char]) -> Layout:
    """Compile a pattern, e.g. ``[b"x ", Num(6), b" ", Char(), b"\\n"]``."""
    tpl: list[int] = []
    keep: list[bool] = []
    scale: list[float] = []
    limit: list[float] = []
    dcol, dnum, dpow, zcol, znum, zpow, scol, ccol = ([] for _ in range(8))
    for part in parts:
        if isinstance(part, bytes):
            tpl.extend(part)
            keep.extend([True] * len(part))
        elif isinstance(part, Char):
            ccol.append(len(tpl))
            tpl.append(ord("?"))
            keep.append(True)
        else:
            f, dec, wid = len(scale), part.decimals, part.width
            scale.append(10.0 ** dec)
            limit.append(10.0 ** (dec + wid))
            scol.append(len(tpl))
            tpl.append(ord("-"))
            keep.append(False)
            for place in range(wid - 1, -1, -1):  # integer digits, most significant first
                if place > 0:
                    zcol.append(len(tpl))
                    znum.append(f)
                    zpow.append(10 ** (dec + place))
                dcol.append(len(tpl))
                dnum.append(f)
                dpow.append(dec + place)
                tpl.append(ord("0"))
                keep.append(place == 0)
            if dec:
                tpl.append(ord("."))
                keep.append(True)
            for place in range(dec - 1, -1, -1):
                dcol.append(len(tpl))
                dnum.append(f)
                dpow.append(place)
                tpl.append(ord("0"))
                keep.append(True)

    def ix(x: list[int]) -> Idx:
        return np.array(x, dtype=np.intp)

    n_places = max(dpow) + 1 if dpow else 1
    return Layout(np.array(tpl, dtype=np.uint8), np.array(keep, dtype=bool), np.array(scale),
                  np.array(limit), ix(dcol),
                  ix([f * n_places + q for f, q in zip(dnum, dpow, strict=True)]),
                  np.power(10.0, np.arange(n_places, dtype=np.float64)),
                  ix(zcol), ix(znum), np.array(zpow, dtype=np.float64), ix(scol), ix(ccol))


def render(lay: Layout, values: Arr, chars: npt.NDArray[np.uint8] | None = None
           ) -> tuple[bytes, Idx] | None:
    """R rows of ``lay`` from ``values (R, F)`` and ``chars (R, H)``: the text of all rows, and
    each row's length. None when a value is not finite or too wide for its ``Num``."""
    rounded = np.rint(np.abs(values) * lay.scale)
    if not (rounded < lay.limit).all():  # NaN compares False
        return None
    rows = values.shape[0]
    # floor(n / 10^p) is exact in floating point for integers n < 2^53: its last digit is p's
    digits = np.fmod(np.floor(rounded[..., None] / lay.places), 10.0)  # (R, F, P)
    buf = np.empty((rows, len(lay.template)), dtype=np.uint8)
    buf[:] = lay.template
    buf[:, lay.digit_col] = digits.reshape(rows, -1).take(lay.digit_at, axis=1) + 48.0
    if chars is not None:
        buf[:, lay.char_col] = chars
    keep = np.empty(buf.shape, dtype=bool)
    keep[:] = lay.keep
    keep[:, lay.lead_col] = rounded.take(lay.lead_num, axis=1) >= lay.lead_pow
    keep[:, lay.sign_col] = (values < 0) & (rounded > 0)
    return buf[keep].tobytes(), keep.sum(axis=1)
