"""The mergeable quantile sketch against numpy quantiles of the concatenated data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datasets4d.summaries.sketch import MAX_BINS, QuantileSketch, VectorSketch

QS = np.array([0.0, 0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99, 1.0])


def _episodes(rng, n=300):
    """Streams unlike each other: shifted normals, a heavy tail, discrete values, a constant one."""
    parts = []
    for i in range(n):
        size = int(rng.integers(5, 400))
        kind = i % 4
        if kind == 0:
            parts.append(rng.normal(i * 0.01, 1 + i % 3, size))
        elif kind == 1:
            parts.append(rng.standard_cauchy(size) * 0.1)
        elif kind == 2:
            parts.append(rng.integers(-3, 4, size).astype(float))
        else:
            parts.append(np.full(size, 0.5))
    return parts


def test_merged_quantiles_within_one_bin_of_numpy():
    rng = np.random.default_rng(0)
    parts = _episodes(rng)
    data = np.concatenate(parts)
    merged = QuantileSketch.merged(QuantileSketch.from_values(p) for p in parts)
    err = np.abs(merged.quantile(QS) - np.quantile(data, QS))
    assert merged.n == data.size
    assert np.all(err <= merged.bin_width), (err, merged.bin_width)
    # the stated bound: one bin < 2 * range / (MAX_BINS - 2)
    assert merged.bin_width < 2 * (data.max() - data.min()) / (MAX_BINS - 2)
    assert merged.quantile(0.0)[0] == data.min() and merged.quantile(1.0)[0] == data.max()


def test_merge_is_exact_and_order_independent():
    rng = np.random.default_rng(1)
    parts = [rng.normal(0, s, int(rng.integers(1, 200))) for s in rng.uniform(0.01, 50, 60)]
    direct = QuantileSketch.from_values(np.concatenate(parts))
    pairwise = QuantileSketch()
    for i in rng.permutation(len(parts)):
        pairwise.merge(QuantileSketch.from_dict(json.loads(json.dumps(QuantileSketch.from_values(parts[i]).to_dict()))))
    many = QuantileSketch.merged(QuantileSketch.from_values(p) for p in parts[::-1])
    for s in (pairwise, many):
        assert (s.exp, s.offset, s.n, s.min, s.max) == (direct.exp, direct.offset, direct.n, direct.min, direct.max)
        np.testing.assert_array_equal(np.trim_zeros(s.counts), np.trim_zeros(direct.counts))


def test_never_averaging_quantiles():
    """Two episodes far apart: averaging their medians gives a value no frame has."""
    a, b = np.zeros(1000), np.full(10, 100.0)
    merged = QuantileSketch.merged([QuantileSketch.from_values(a), QuantileSketch.from_values(b)])
    assert abs(merged.quantile(0.5)[0] - np.median(np.r_[a, b])) <= merged.bin_width
    averaged = (np.median(a) * 1000 + np.median(b) * 10) / 1010
    assert abs(merged.quantile(0.5)[0] - averaged) > 0.5


@pytest.mark.parametrize(
    "values",
    [
        np.full(50, 3.7),
        np.array([1e300, -1e300, 5.0]),
        np.array([1e-12, 2e-12, 3e-12]),
        np.arange(1_000_000, dtype=float),
    ],
)
def test_edge_ranges(values):
    s = QuantileSketch.from_values(values)
    err = np.abs(s.quantile(QS) - np.quantile(values, QS))
    assert np.all(err <= s.bin_width)


def test_nonfinite_values_are_counted_apart():
    s = QuantileSketch.from_values(np.array([1.0, np.nan, 2.0, np.inf]))
    assert s.n == 2 and s.nonfinite == 2
    assert QuantileSketch().to_dict() == {"n": 0}
    assert np.isnan(QuantileSketch().quantile(0.5)[0])


def test_streaming_add_matches_one_shot():
    rng = np.random.default_rng(2)
    data = rng.gamma(2.0, 3.0, 200_000)
    s = QuantileSketch()
    for chunk in np.array_split(data, 37):
        s.add(chunk)
    one = QuantileSketch.from_values(data)
    s._flush()
    assert s.exp == one.exp and s.n == one.n
    np.testing.assert_array_equal(np.trim_zeros(s.counts), np.trim_zeros(one.counts))


def test_vector_sketch_per_dimension():
    rng = np.random.default_rng(3)
    eps = [rng.normal([0, 10, -5], [1, 0.1, 20], (int(rng.integers(10, 100)), 3)) for _ in range(20)]
    sketches = []
    for e in eps:
        v = VectorSketch()
        for row in e:
            v.add(row)
        sketches.append(VectorSketch.from_list(v.to_list()))
    merged = VectorSketch()
    for v in sketches:
        merged.merge(v)
    data = np.concatenate(eps)
    err = np.abs(merged.quantile(QS) - np.quantile(data, QS, axis=0))
    assert np.all(err <= merged.bin_widths()[None, :])
