"""nscbf.decimate: the online min/max decimation the report plots, against a per-bin oracle written
here with plain loops over the whole series, and its bounded size whatever the series' length."""

import numpy as np
import pytest

from nscbf.decimate import Decimator


def oracle(t: np.ndarray, y: np.ndarray, m: int) -> list[tuple]:
    """Per bin of m ticks: its first, min, max and last finite (t, y) in time order, a point at one time once;
    ("gap", t of the bin's first tick) for a bin without a finite value."""
    out: list[tuple] = []
    for s in range(0, t.size, m):
        tt, yy = t[s:s + m], y[s:s + m]
        finite = np.flatnonzero(~np.isnan(yy))
        if finite.size == 0:
            out.append(("gap", tt[0]))
            continue
        picks = {finite[0], finite[-1], int(np.nanargmin(yy)), int(np.nanargmax(yy))}
        out.extend((tt[i], yy[i]) for i in sorted(picks))
    return out


def feed(d: Decimator, t: np.ndarray, y: np.ndarray, chunks: list[int]) -> None:
    i = j = 0
    while i < t.size:
        c = chunks[j % len(chunks)]
        d.add(t[i:i + c], {"a": y[i:i + c, 0], "pair": y[i:i + c, 1:]})
        i, j = i + c, j + 1


@pytest.mark.parametrize(("n", "chunks", "max_bins"), [(10_000, [4096], 256), (10_001, [7, 1000, 3], 64),
                                                        (100, [13], 256), (54_321, [4096], 2048)])
def test_curves_are_the_per_bin_first_min_max_last(n, chunks, max_bins) -> None:
    rng = np.random.default_rng(n)
    t = np.arange(n) * 1e-3
    y = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    y[rng.random((n, 3)) < 0.05] = np.nan  # isolated missing values
    y[500:900, 1] = np.nan  # a gap wider than a bin
    y[:, 2] = np.round(y[:, 2])  # ties: the first occurrence counts, as np.argmin
    d = Decimator(max_bins)
    feed(d, t, y, chunks)
    assert d.ticks == n
    assert len(d) <= max_bins and (n <= max_bins or len(d) > max_bins // 2)
    if n <= max_bins:
        assert d.ticks_per_bin == 1
    for name, column, values in (("a", None, y[:, 0]), ("pair", 0, y[:, 1]), ("pair", 1, y[:, 2])):
        x, v = d.curve(name, column)
        got = [("gap", xx) if np.isnan(vv) else (xx, vv) for xx, vv in zip(x, v)]
        assert got == oracle(t, values, d.ticks_per_bin), name
        assert d.min(name, column) == np.nanmin(values) and d.max(name, column) == np.nanmax(values)
        t0, t1, lo, hi = d.bins(name, column)
        m = d.ticks_per_bin
        last = t[m - 1::m] if n % m == 0 else np.r_[t[m - 1::m], t[-1]]
        assert np.array_equal(t0, t[::m]) and np.array_equal(t1, last)
        assert np.array_equal(lo, [np.nan if np.isnan(values[s:s + m]).all() else np.nanmin(values[s:s + m])
                                   for s in range(0, n, m)], equal_nan=True)
    # few ticks: the curve is the series itself
    if n <= max_bins:
        x, v = d.curve("a")
        finite = ~np.isnan(y[:, 0])
        assert np.array_equal(x[~np.isnan(v)], t[finite]) and np.array_equal(v[~np.isnan(v)], y[finite, 0])


def test_what_is_kept_does_not_grow_with_the_series_length() -> None:
    """The report's memory per curve: a series 100 times longer keeps no more bins nor points."""
    kept = {}
    for n in (20_000, 2_000_000):
        t = np.arange(n) * 1e-3
        y = np.c_[np.sin(t * 7.0) + 0.1 * np.sin(t * 301.0), np.cos(t), np.sin(t)]  # wiggles within a bin
        d = Decimator(1024)
        feed(d, t, y, [4096])
        x, _ = d.curve("a")
        kept[n] = len(d), x.size
        assert 512 < len(d) <= 1024 and x.size <= 4 * 1024, (n, kept[n])
        assert d.min("a") == y[:, 0].min() and d.max("a") == y[:, 0].max()
    assert d.ticks_per_bin == 2048  # 2,000,000 ticks in 977 bins


def test_bad_use_is_an_error() -> None:
    with pytest.raises(ValueError, match="power of two"):
        Decimator(1000)
    d = Decimator(8)
    d.add(np.arange(3.0), {"a": np.zeros(3), "b": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="expected"):
        d.add(np.arange(3.0), {"a": np.zeros(3)})
    with pytest.raises(ValueError, match="b has 2 columns"):
        d.curve("b")
    with pytest.raises(KeyError, match="no series 'c'"):
        d.curve("c")
