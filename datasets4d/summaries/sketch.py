"""A mergeable quantile sketch: a histogram on a power-of-two grid, one per vector dimension.

Bins are ``[i·w, (i+1)·w)`` with ``w = 2**k``. A sketch uses the finest ``k`` for which
its values span at most ``MAX_BINS`` bins. Two sketches merge exactly: the finer one is
coarsened to the coarser grid (each coarse bin is the union of ``2**Δk`` fine bins, so no
count moves across a bin boundary), counts are added, and the result is coarsened further
until it spans ``MAX_BINS`` again. Merging is therefore associative and commutative and
gives the same histogram as sketching the concatenated data directly.

Error bound: every value lies in its bin, so placing the values of a bin evenly inside it
moves each order statistic by less than one bin width ``w``; numpy's linear quantile of the
concatenated data and :meth:`QuantileSketch.quantile` differ by less than ``w``, and
``w < 2·(max − min) / (MAX_BINS − 2)`` (about 0.2 % of the value range; for a range
narrower than ``2**-59·max|x|``, w is at most that, as bin indices must fit in int64). Per-episode
quantiles are never averaged: episodes' sketches are merged, then queried.
"""

from __future__ import annotations

import base64
import zlib
from typing import Any, Iterable, Sequence

import numpy as np

MAX_BINS = 1024
MIN_EXP = -60  # finest bin width 2**-60: a constant stream collapses into one such bin
MAX_EXP = 1023


def _exponent_for(lo: float, hi: float, start: int = MIN_EXP) -> int:
    """Smallest k >= start such that [lo, hi] spans at most MAX_BINS bins of width 2**k.

    Bin indices must also fit in int64, so k >= log2(max |x|) - 60. Both conditions only
    grow with the data's range, which is what makes merging order-independent.
    """
    k = max(start, MIN_EXP)
    span = hi - lo
    big = max(abs(lo), abs(hi))
    if big > 0:
        k = max(k, int(np.ceil(np.log2(big))) - 60)
    if span > 0:  # jump close to the answer, then step (floor effects need at most a few steps)
        k = max(k, int(np.floor(np.log2(span / MAX_BINS))) - 1)
    while k < MAX_EXP and np.floor(np.ldexp(hi, -k)) - np.floor(np.ldexp(lo, -k)) + 1 > MAX_BINS:
        k += 1
    return k


def _count_dtype(top: int) -> str:
    return "<u1" if top < 2**8 else "<u2" if top < 2**16 else "<u4" if top < 2**32 else "<u8"


def encode_counts(counts: np.ndarray) -> str:
    """Counts as base64(zlib(smallest unsigned little-endian type)): compact JSON, fast to decode."""
    dtype = _count_dtype(int(counts.max()) if counts.size else 0)
    return dtype[1:] + ":" + base64.b64encode(zlib.compress(counts.astype(dtype).tobytes(), 1)).decode()


def decode_counts(text: str, widen: bool = True) -> np.ndarray:
    """Inverse of encode_counts; widen=False keeps the stored (small) integer type, read-only."""
    dtype, data = text.split(":", 1)
    counts = np.frombuffer(zlib.decompress(base64.b64decode(data)), dtype="<" + dtype)
    return counts.astype(np.int64) if widen else counts


def _coarsen_many(parts: list["QuantileSketch"], k: int) -> tuple[int, np.ndarray]:
    """Sum many histograms on the 2**k grid: (first bin, counts).

    A part's coarse bin ``c`` covers its fine bins ``[c·2**s, (c+1)·2**s)`` (s = k − exp),
    summed with one ``np.add.reduceat`` per part (a plain slice add when s = 0), into one
    preallocated array: a few microseconds per part plus one pass over its counts.
    """
    shifts = [min(k - p.exp, 62) for p in parts]
    c0 = [p.offset >> s for p, s in zip(parts, shifts)]  # Python's >> floors, negatives included
    c1 = [(p.offset + len(p.counts) - 1) >> s for p, s in zip(parts, shifts)]
    first = min(c0)
    out = np.zeros(max(c1) - first + 1, np.int64)
    for p, s, a, b in zip(parts, shifts, c0, c1):
        if s == 0:
            out[a - first : b - first + 1] += p.counts
        elif a == b:
            out[a - first] += int(p.counts.sum(dtype=np.int64))
        else:
            starts = (np.arange(a + 1, b + 1, dtype=np.int64) << s) - p.offset
            out[a - first : b - first + 1] += np.add.reduceat(p.counts, np.concatenate([[0], starts]), dtype=np.int64)
    return first, out


class QuantileSketch:
    """Histogram sketch of a stream of scalars (see the module docstring for the error bound)."""

    __slots__ = ("exp", "offset", "counts", "n", "min", "max", "nonfinite", "_buffer", "_buffered")

    BUFFER = 1 << 16  # values kept raw before being folded into the histogram

    def __init__(self) -> None:
        self.exp = MIN_EXP
        self.offset = 0  # index of counts[0] on the 2**exp grid
        self.counts = np.zeros(0, np.int64)
        self.n = 0
        self.min = np.inf
        self.max = -np.inf
        self.nonfinite = 0
        self._buffer: list[np.ndarray] = []
        self._buffered = 0

    # ----- building ------------------------------------------------------------------------

    @classmethod
    def from_values(cls, values: np.ndarray) -> "QuantileSketch":
        """A sketch of the given values (non-finite values are counted apart, not sketched)."""
        s = cls()
        s.add(values)
        s._flush()
        return s

    def add(self, values) -> None:
        """Fold in values (any shape); cheap per call, histogrammed in batches."""
        v = np.asarray(values, np.float64).ravel()
        if not v.size:
            return
        self._buffer.append(v)
        self._buffered += v.size
        if self._buffered >= self.BUFFER:
            self._flush()

    def _flush(self) -> None:
        if not self._buffer:
            return
        v = np.concatenate(self._buffer)
        self._buffer, self._buffered = [], 0
        finite = np.isfinite(v)
        self.nonfinite += int(v.size - finite.sum())
        v = v[finite]
        if not v.size:
            return
        lo, hi = float(v.min()), float(v.max())
        k = _exponent_for(lo, hi)
        idx = np.floor(np.ldexp(v, -k)).astype(np.int64)
        first = int(idx.min())
        other = QuantileSketch()
        other.exp, other.offset, other.counts = k, first, np.bincount(idx - first)
        other.n, other.min, other.max = int(v.size), lo, hi
        self._merge_histogram(other)

    def merge(self, other: "QuantileSketch") -> "QuantileSketch":
        """Fold another sketch into this one (exact; see the module docstring); returns self."""
        self._flush()
        other._flush()
        self.nonfinite += other.nonfinite
        if other.n:
            self._merge_histogram(other)
        return self

    @classmethod
    def merged(cls, sketches: Iterable["QuantileSketch"]) -> "QuantileSketch":
        """One sketch of many (same result as merging pairwise, in one vectorised pass)."""
        sketches = list(sketches)
        for s in sketches:
            s._flush()
        parts = [s for s in sketches if s.n]
        out = cls()
        out.nonfinite = sum(s.nonfinite for s in sketches)
        if not parts:
            return out
        lo, hi = min(s.min for s in parts), max(s.max for s in parts)
        k = _exponent_for(lo, hi, max(s.exp for s in parts))
        out.exp = k
        out.offset, out.counts = _coarsen_many(parts, k)
        out.n, out.min, out.max = sum(s.n for s in parts), lo, hi
        return out

    def _merge_histogram(self, other: "QuantileSketch") -> None:
        if not self.n:
            self.exp, self.offset, self.counts = other.exp, other.offset, other.counts.copy()
            self.n, self.min, self.max = other.n, other.min, other.max
            return
        lo, hi = min(self.min, other.min), max(self.max, other.max)
        k = _exponent_for(lo, hi, max(self.exp, other.exp))
        self.offset, self.counts = _coarsen_many([self, other], k)
        self.exp = k
        self.n += other.n
        self.min, self.max = lo, hi

    # ----- querying ------------------------------------------------------------------------

    @property
    def bin_width(self) -> float:
        """Width of the bins: the bound on any quantile's error."""
        self._flush()
        return float(np.ldexp(1.0, self.exp))

    def quantile(self, qs: float | Sequence[float]) -> np.ndarray:
        """Quantiles like numpy's default (linear) method, each within one bin width of it."""
        self._flush()
        q = np.atleast_1d(np.asarray(qs, np.float64))
        if not self.n:
            return np.full(q.shape, np.nan)
        w = np.ldexp(1.0, self.exp)
        cum = np.cumsum(self.counts, dtype=np.int64)
        rank = q * (self.n - 1)
        lo_r, hi_r = np.floor(rank).astype(np.int64), np.ceil(rank).astype(np.int64)

        def position(r: np.ndarray) -> np.ndarray:
            b = np.searchsorted(cum, r, side="right")
            before = np.where(b > 0, cum[np.maximum(b - 1, 0)], 0)
            inside = (r - before + 0.5) / self.counts[b]
            pos = (self.offset + b + inside) * w
            # the extreme order statistics are known exactly
            return np.where(r <= 0, self.min, np.where(r >= self.n - 1, self.max, pos))

        frac = rank - lo_r
        est = (1 - frac) * position(lo_r) + frac * position(hi_r)
        return np.clip(est, self.min, self.max)

    def histogram(self, bins: int = 50) -> tuple[np.ndarray, np.ndarray]:
        """(counts, edges) regridded to at most `bins` bins, for plots."""
        self._flush()
        if not self.n:
            return np.zeros(0, np.int64), np.zeros(1)
        w = np.ldexp(1.0, self.exp)
        factor = max(1, int(np.ceil(len(self.counts) / bins)))
        padded = np.zeros(-(-len(self.counts) // factor) * factor, np.int64)
        padded[: len(self.counts)] = self.counts
        counts = padded.reshape(-1, factor).sum(axis=1)
        edges = (self.offset + np.arange(len(counts) + 1) * factor) * w
        return counts, edges

    def mean(self) -> float:
        """Approximate mean (bin centres); exact moments live beside the sketch where needed."""
        self._flush()
        if not self.n:
            return float("nan")
        w = np.ldexp(1.0, self.exp)
        centres = (self.offset + np.arange(len(self.counts)) + 0.5) * w
        return float(np.clip((centres * self.counts).sum() / self.n, self.min, self.max))

    # ----- serialising -----------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (counts packed; see encode_counts)."""
        self._flush()
        out: dict[str, Any] = {"n": self.n}
        if self.n:
            out.update(exp=self.exp, offset=self.offset, min=self.min, max=self.max, counts=encode_counts(self.counts))
        if self.nonfinite:
            out["nonfinite"] = self.nonfinite
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "QuantileSketch":
        """Inverse of to_dict."""
        s = cls()
        s.n = int(d.get("n", 0))
        s.nonfinite = int(d.get("nonfinite", 0))
        if s.n:
            s.exp, s.offset = int(d["exp"]), int(d["offset"])
            s.min, s.max = float(d["min"]), float(d["max"])
            s.counts = decode_counts(d["counts"])
        return s


class VectorSketch:
    """One QuantileSketch per dimension of a vector stream (state, action, ...)."""

    def __init__(self, dims: Iterable[QuantileSketch] = ()) -> None:
        self.dims: list[QuantileSketch] = list(dims)
        self._rows: list[np.ndarray] = []

    def add(self, v) -> None:
        """Fold in one vector (buffered: the per-dimension histograms are built in batches)."""
        self._rows.append(np.asarray(v, np.float64).ravel())
        if len(self._rows) >= 4096:
            self._flush()

    def add_rows(self, rows: np.ndarray) -> None:
        """Fold in a [N, D] block of vectors."""
        self._flush()
        rows = np.asarray(rows, np.float64).reshape(len(rows), -1)
        self._fold(rows)

    def _flush(self) -> None:
        if self._rows:
            rows, self._rows = self._rows, []
            dim = max(len(r) for r in rows)
            block = np.full((len(rows), dim), np.nan)
            for i, r in enumerate(rows):
                block[i, : len(r)] = r
            self._fold(block)

    def _fold(self, block: np.ndarray) -> None:
        while len(self.dims) < block.shape[1]:
            self.dims.append(QuantileSketch())
        for d in range(block.shape[1]):
            self.dims[d].merge(QuantileSketch.from_values(block[:, d]))

    def merge(self, other: "VectorSketch") -> "VectorSketch":
        """Fold another vector sketch into this one, dimension by dimension (exact); returns self."""
        self._flush()
        other._flush()
        while len(self.dims) < len(other.dims):
            self.dims.append(QuantileSketch())
        for a, b in zip(self.dims, other.dims):
            a.merge(b)
        return self

    def quantile(self, qs: Sequence[float]) -> np.ndarray:
        """[len(qs), D] quantiles."""
        self._flush()
        return np.stack([s.quantile(qs) for s in self.dims], axis=1) if self.dims else np.zeros((len(qs), 0))

    def bin_widths(self) -> np.ndarray:
        """Each dimension's bin width: the bound on its quantiles' error."""
        self._flush()
        return np.array([s.bin_width for s in self.dims])

    def to_list(self) -> dict[str, Any]:
        """JSON-able form, every dimension's counts packed into one blob (one decode per vector)."""
        self._flush()
        for d in self.dims:
            d._flush()
        counts = [d.counts for d in self.dims]
        allc = np.concatenate(counts) if counts else np.zeros(0, np.int64)
        return {
            "n": [d.n for d in self.dims],
            "exp": [d.exp for d in self.dims],
            "offset": [d.offset for d in self.dims],
            "min": [d.min if d.n else None for d in self.dims],
            "max": [d.max if d.n else None for d in self.dims],
            "nonfinite": [d.nonfinite for d in self.dims],
            "lengths": [len(c) for c in counts],
            "counts": encode_counts(allc),
        }

    @classmethod
    def from_list(cls, packed: dict[str, Any] | list[dict[str, Any]] | None) -> "VectorSketch":
        """Inverse of to_list (also accepts a list of per-dimension QuantileSketch dicts)."""
        if not packed:
            return cls()
        if isinstance(packed, list):
            return cls(QuantileSketch.from_dict(d) for d in packed)
        allc = decode_counts(packed["counts"], widen=False)  # mostly merged next: no need to widen every count
        ends = np.cumsum(packed["lengths"])
        dims = []
        for i, end in enumerate(ends):
            s = QuantileSketch()
            s.n, s.exp, s.offset, s.nonfinite = (
                int(packed["n"][i]),
                int(packed["exp"][i]),
                int(packed["offset"][i]),
                int(packed["nonfinite"][i]),
            )
            if s.n:
                s.min, s.max = float(packed["min"][i]), float(packed["max"][i])
                s.counts = allc[end - packed["lengths"][i] : end]
            dims.append(s)
        return cls(dims)
