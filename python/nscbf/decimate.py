"""Series decimated online for plotting: what a line plot of the full-rate series shows, from a bounded
number of points whatever the episode's length.

    env = Decimator(max_bins=2048)
    for chunk in stream:                         # consecutive ticks
        env.add(chunk["t"], {"h": chunk["truth_h_min"], "centre": chunk["centre"]})
    x, y = env.curve("h")                        # a line plot of these looks like one of every tick
    x, y = env.curve("centre", 3)                # column 3 of an (N, n) series
    t0, t1, lo, hi = env.bins("centre", 3)       # per bin: first and last tick time, min and max

The ticks are grouped in bins of `ticks_per_bin` consecutive ticks (a power of two): one tick per bin
until the ticks fill max_bins bins, then neighbouring bins merge pairwise, so an episode ends with
between max_bins / 2 and max_bins bins (one tick each while it has fewer ticks than max_bins: its curves
are then the series themselves). Each bin keeps per column its first, smallest, largest and last value
with their times (the M4 aggregation of Jugel et al., VLDB 2014), so a curve has at most 4 points per bin.
With at least one bin per pixel column, the line drawn through them covers the same pixels as the
full-rate one: per column the same extremes, joined to the neighbouring columns at the same values.
NaN (a value that does not exist at a tick) counts as absent: a bin whose values are all NaN gives one
NaN point, a gap in the line, as a gap of that width shows in the full-rate plot; isolated NaN ticks
(narrower than a bin, so than a pixel) do not.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: Default bin count: at least 1,024 bins, more than the pixel columns of the report's widest axes (~900).
MAX_BINS = 2048

_POINTS = ("first", "min", "max", "last")


class _Bins:
    """Per bin and column: value and time of the first, min, max and last finite value (NaN values and
    the bin's first tick time where a bin has none); per bin the times of its first and last tick."""

    def __init__(self, t0: F64, t1: F64, value: dict[str, F64], time: dict[str, F64]) -> None:
        self.t0, self.t1, self.value, self.time = t0, t1, value, time

    def __len__(self) -> int:
        return int(self.t0.size)

    @staticmethod
    def reduce(t: F64, y: F64, starts: NDArray[np.intp]) -> _Bins:
        """Bins of the ticks t (n,), values y (n, c), a bin starting at each index of `starts`."""
        n = t.size
        finite = ~np.isnan(y)
        idx = np.arange(n)[:, None]
        big = np.iinfo(np.intp).max
        nobody = ~np.logical_or.reduceat(finite, starts, axis=0)
        value: dict[str, F64] = {}
        time: dict[str, F64] = {}
        first_tick = np.repeat(starts[:, None], y.shape[1], axis=1)
        pos = {"first": np.minimum.reduceat(np.where(finite, idx, big), starts, axis=0),
               "last": np.maximum.reduceat(np.where(finite, idx, -1), starts, axis=0)}
        lengths = np.diff(np.r_[starts, n])
        for kind, fill, reduce in (("min", np.inf, np.minimum), ("max", -np.inf, np.maximum)):
            extreme = reduce.reduceat(np.where(finite, y, fill), starts, axis=0)
            hit = finite & (y == np.repeat(extreme, lengths, axis=0))
            pos[kind] = np.minimum.reduceat(np.where(hit, idx, big), starts, axis=0)  # the first, as np.argmin
        for kind in _POINTS:
            p = np.where(nobody, first_tick, pos[kind])
            value[kind] = np.where(nobody, np.nan, np.take_along_axis(y, p, axis=0))
            time[kind] = t[p]
        return _Bins(t[starts], t[np.r_[starts[1:], n] - 1], value, time)

    @staticmethod
    def merge(a: _Bins, b: _Bins) -> _Bins:
        """Bin i of a with bin i of b (b's ticks after a's): ties go to the earlier, as np.argmin."""
        value: dict[str, F64] = {}
        time: dict[str, F64] = {}
        a_none, b_none = np.isnan(a.value["min"]), np.isnan(b.value["min"])
        take_b = {"first": a_none & ~b_none, "last": ~b_none,
                  "min": ~b_none & (a_none | (b.value["min"] < a.value["min"])),
                  "max": ~b_none & (a_none | (b.value["max"] > a.value["max"]))}
        for kind in _POINTS:
            value[kind] = np.where(take_b[kind], b.value[kind], a.value[kind])
            time[kind] = np.where(take_b[kind], b.time[kind], a.time[kind])
        return _Bins(a.t0, b.t1, value, time)

    def slice(self, s: slice) -> _Bins:
        return _Bins(self.t0[s], self.t1[s], {k: v[s] for k, v in self.value.items()},
                     {k: v[s] for k, v in self.time.items()})

    @staticmethod
    def concat(parts: list[_Bins]) -> _Bins:
        return _Bins(np.concatenate([p.t0 for p in parts]), np.concatenate([p.t1 for p in parts]),
                     {k: np.concatenate([p.value[k] for p in parts]) for k in _POINTS},
                     {k: np.concatenate([p.time[k] for p in parts]) for k in _POINTS})


class Decimator:
    """Named series (1-D, or 2-D with one curve per column) fed chunk by chunk, kept as at most max_bins
    bins (see the module doc); every add must give the same names and column counts."""

    def __init__(self, max_bins: int = MAX_BINS) -> None:
        if max_bins < 2 or max_bins & (max_bins - 1):
            raise ValueError(f"max_bins must be a power of two >= 2, got {max_bins}")
        self.max_bins = max_bins
        self.ticks = 0
        self.ticks_per_bin = 1
        self._columns: dict[str, slice] = {}
        self._bins: _Bins | None = None

    def add(self, t: F64, series: dict[str, F64]) -> None:
        t = np.asarray(t, dtype=float)
        if t.size == 0:
            return
        cols = [np.asarray(v, dtype=float).reshape(t.size, -1) for v in series.values()]
        if not self._columns:
            widths = np.cumsum([0, *(c.shape[1] for c in cols)])
            self._columns = {name: slice(a, b) for name, a, b in zip(series, widths[:-1], widths[1:])}
        elif list(series) != list(self._columns):
            raise ValueError(f"series {list(series)}, expected {list(self._columns)}")
        y = np.concatenate(cols, axis=1)
        while True:  # bins of ticks_per_bin ticks counted from the first tick ever fed
            m = self.ticks_per_bin
            k = self.ticks + np.arange(t.size)
            starts = np.flatnonzero(np.r_[True, k[1:] // m != k[:-1] // m])
            new = _Bins.reduce(t, y, starts)
            bins = self._bins
            if bins is not None and self.ticks % m:  # the chunk's first bin continues the open last bin
                head = _Bins.merge(bins.slice(slice(-1, None)), new.slice(slice(0, 1)))
                new = _Bins.concat([bins.slice(slice(0, -1)), head, new.slice(slice(1, None))])
            elif bins is not None:
                new = _Bins.concat([bins, new])
            if len(new) <= self.max_bins:
                break
            # too many: coarser bins for everything so far (this chunk re-reduced at the new width)
            self._coarsen()
        self._bins = new
        self.ticks += t.size

    def _coarsen(self) -> None:
        """Doubles ticks_per_bin, merging the kept bins pairwise (an odd last one stays: the open bin)."""
        self.ticks_per_bin *= 2
        bins = self._bins
        if bins is None:
            return
        pairs = len(bins) // 2
        merged = _Bins.merge(bins.slice(slice(0, 2 * pairs, 2)), bins.slice(slice(1, 2 * pairs, 2)))
        self._bins = _Bins.concat([merged, bins.slice(slice(2 * pairs, None))]) if len(bins) % 2 else merged

    def __len__(self) -> int:
        """The number of bins kept."""
        return 0 if self._bins is None else len(self._bins)

    def _column(self, name: str, column: int | None) -> int:
        try:
            cols = self._columns[name]
        except KeyError:
            raise KeyError(f"no series {name!r} (series: {', '.join(self._columns)})") from None
        width = cols.stop - cols.start
        if column is None and width != 1:
            raise ValueError(f"{name} has {width} columns: say which")
        c = 0 if column is None else column
        if not 0 <= c < width:
            raise IndexError(f"{name} has {width} columns, not column {c}")
        return cols.start + c

    def __contains__(self, name: str) -> bool:
        return name in self._columns

    def columns(self, name: str) -> int:
        """How many columns (curves) the series has."""
        cols = self._columns[name]
        return cols.stop - cols.start

    def curve(self, name: str, column: int | None = None) -> tuple[F64, F64]:
        """The points to draw (time, value): per bin its first, min, max and last in time order, a
        point repeated at one time once."""
        if self._bins is None:
            return np.zeros(0), np.zeros(0)
        c = self._column(name, column)
        b = self._bins
        times = np.stack([b.time[k][:, c] for k in _POINTS], axis=1)
        values = np.stack([b.value[k][:, c] for k in _POINTS], axis=1)
        order = np.argsort(times, axis=1, kind="stable")
        x, y = np.take_along_axis(times, order, axis=1).ravel(), np.take_along_axis(values, order, axis=1).ravel()
        keep = np.r_[True, x[1:] != x[:-1]]
        return x[keep], y[keep]

    def bins(self, name: str, column: int | None = None) -> tuple[F64, F64, F64, F64]:
        """Per bin: the time of its first and last tick, the smallest and the largest value."""
        if self._bins is None:
            return (np.zeros(0),) * 4
        c = self._column(name, column)
        b = self._bins
        return b.t0, b.t1, b.value["min"][:, c], b.value["max"][:, c]

    def min(self, name: str, column: int | None = None) -> float:
        """The smallest value of every tick fed (NaN if none is finite)."""
        lo = self.bins(name, column)[2]
        return float(np.nanmin(lo)) if np.any(~np.isnan(lo)) else float("nan")

    def max(self, name: str, column: int | None = None) -> float:
        """The largest value of every tick fed (NaN if none is finite)."""
        hi = self.bins(name, column)[3]
        return float(np.nanmax(hi)) if np.any(~np.isnan(hi)) else float("nan")
