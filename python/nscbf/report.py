"""`nscbf report DIR [--out OUTDIR]`: the paper's figures and Table I, drawn from the recordings in DIR.

For every `*.mcap` in DIR (a run of one variant, `<scenario>.mcap`, or of all three,
`<scenario>-<variant>.mcap`; scenario and variant are read from the recording's metadata):
  <stem>-fig3.png        ns_qp recordings: the paper's Fig. 3 (h_min, k_n + dk_n, d_n + dd_n, QP active shaded)
  <stem>-distances.png   every recording: head-to-link distance D_i per link (MuJoCo truth) and D_s,i
  <scenario>-fig4.png    per scenario: |q - q_mid| of each variant recorded (the paper's Fig. 4)
  table1.md              the Table I analog for every recording beside the paper's values
Every number comes from the recording alone (metrics recomputed with nscbf.metrics.compute_metrics).
Memory does not grow with the recordings' length: each is read in one pass, and every curve is drawn from
the extremes of at most 2,048 bins of ticks (at least one bin per pixel column, so it looks the same as
drawn tick by tick; a recording of at most 2,048 ticks is drawn tick by tick).

How: nscbf.recording.SeriesStream gives the series chunk by chunk, nscbf.metrics.EpisodeMetrics takes
them, nscbf.decimate.Decimator keeps per bin the first, smallest, largest and last value. Each figure is
built by a function returning a matplotlib Figure, so tests can read its lines' data.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from nscbf.decimate import MAX_BINS, Decimator
from nscbf.errors import NscbfError
from nscbf.metrics import EpisodeMetrics, Runs
from nscbf.recording import METRICS_SERIES, RecordingError, RecordingInfo, SeriesStream, metrics_params

if TYPE_CHECKING:  # matplotlib is imported when a figure is drawn: `nscbf --help` stays fast
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

EXIT_OK, EXIT_BAD_INPUT = 0, 2

#: The paper's Table I and QP-active interval (Sec. V, join_boxes).
PAPER = {"t": 1.19, "d_min": 0.25, "ttc": 0.37, "active": (1.18, 3.91)}

#: Variant -> (the paper's name, colour), in the order Fig. 4 draws them.
VARIANTS = {"ns_qp": ("NS+QP", "tab:blue"), "no_qp": ("No QP", "tab:orange"), "no_ns": ("No NS", "tab:green")}
ACTIVE_COLOUR, INFEASIBLE_COLOUR = "#ffd92f", "tab:red"
DPI = 130
#: Series the figures plot besides those of the metrics (drawn when the recording has them).
PLOTTED = ("truth_h_min", "k_applied", "d_applied", "k_n", "d_n")
#: Series drawn as they are recorded (Fig. 3), besides the derived centre, safety_distance and q_mid_dist.
DRAWN = ("truth_h_min", "ctrl_h_min", "k_applied", "d_applied", "k_n", "d_n")


class ReportError(NscbfError, ValueError):
    """Bad input to the report (missing folder, no recordings)."""


@dataclass
class Episode:
    """One recording with what the figures need: its metrics and their parameters, the infeasible
    intervals, and the plotted series decimated (`plot`: DRAWN as recorded, "centre" and
    "safety_distance" per link, "q_mid_dist" = |q - q_mid| from /joint_states)."""

    rec: RecordingInfo
    ticks: int
    t_start: float
    t_end: float  # the end of the last tick
    metrics: dict[str, Any]
    params: dict[str, Any]
    plot: Decimator
    infeasible: list[list[float]]

    @property
    def stem(self) -> str:
        return self.rec.path.stem

    @property
    def title(self) -> str:
        incomplete = "" if self.rec.complete else " (incomplete recording)"
        return f"{self.rec.scenario}, {variant_label(self.rec.variant)}{incomplete}"


def load_episode(path: Path, max_bins: int = MAX_BINS) -> Episode:
    """Reads one recording in one pass, recomputing its metrics and decimating its plotted series to at
    most max_bins bins (RecordingError if it cannot be used)."""
    stream = SeriesStream(path, METRICS_SERIES, optional=("safety_distance_t", *PLOTTED))
    plot = Decimator(max_bins)
    infeasible = Runs()
    acc: EpisodeMetrics | None = None
    params: dict[str, Any] = {}
    t_start = t_last = 0.0
    for chunk in stream:
        t = chunk["t"]
        if acc is None:
            params = metrics_params(stream.info)
            acc = EpisodeMetrics(**params)
            t_start = float(t[0])
        acc.add(chunk)
        infeasible.add(chunk["qp_infeasible"], t)
        plot.add(t, _plotted(chunk, params))
        t_last = float(t[-1])
    if acc is None:
        raise RecordingError(f"{path}: no tick is complete in every channel: nothing to plot")
    t_end = t_last + params["dt"]
    return Episode(stream.info, acc.n, t_start, t_end, acc.result(), params, plot, infeasible.intervals(t_end))


def _plotted(chunk: dict[str, np.ndarray], params: dict[str, Any]) -> dict[str, np.ndarray]:
    """The series the figures draw, of one chunk."""
    centre = chunk["centre"]
    # D_s,i per tick: with several body parts it is that of the part /truth reports at the link
    ds = chunk["safety_distance_t"] if "safety_distance_t" in chunk else np.broadcast_to(
        np.asarray(params["safety_distance"], float).reshape(-1)[-centre.shape[1]:], centre.shape)
    out = {name: chunk[name] for name in DRAWN if name in chunk}
    out.update(centre=centre, safety_distance=ds,
               q_mid_dist=np.linalg.norm(chunk["q"] - np.asarray(params["q_mid"]), axis=1))
    return out


def variant_label(variant: str) -> str:
    name = VARIANTS.get(variant, (variant, ""))[0]
    return f"{name} ({variant})" if name != variant else variant


def _shade(ax: Axes, kind: str, intervals: Sequence[Sequence[float]], label: str | None) -> None:
    """Time intervals tagged gid "<kind>[i]": "active" shaded yellow over the whole height (as in the
    paper), "infeasible" as a red band along the top of the axes."""
    style = ({"color": ACTIVE_COLOUR, "alpha": 0.5} if kind == "active"
             else {"color": INFEASIBLE_COLOUR, "alpha": 0.8, "ymin": 0.94, "ymax": 1.0})
    for i, (a, b) in enumerate(intervals):
        ax.axvspan(a, b, lw=0, label=label if i == 0 else None, **style).set_gid(f"{kind}[{i}]")


def _figure(figsize: tuple[float, float]) -> Figure:
    """A pyplot-free Figure (no global state, saved with the Agg renderer)."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=DPI, layout="constrained")


def _line(ax: Axes, gid: str, curve: tuple[np.ndarray, np.ndarray], **kw: Any) -> None:
    """A data line (x, y) tagged with the name of its series (tests find it by gid)."""
    (line,) = ax.plot(*curve, **kw)
    line.set_gid(gid)


def fig3_figure(ep: Episode) -> Figure:
    """The paper's Fig. 3: h_min (truth and the controller's), k_n + dk_n, d_n + dd_n over t, the QP's
    active intervals shaded yellow (infeasible ticks red)."""
    s = ep.plot
    fig = _figure((8, 7))
    axes = fig.subplots(3, 1, sharex=True)
    active = ep.metrics["qp_active_intervals"]
    for i, ax in enumerate(axes):
        _shade(ax, "active", active, "QP constraint (34) active" if i == 0 else None)
        _shade(ax, "infeasible", ep.infeasible, "QP infeasible: fallback" if i == 0 else None)
        ax.grid(True, alpha=0.3)
    ax_h, ax_k, ax_d = axes
    ax_h.axhline(0.0, color="black", lw=0.8)
    if "truth_h_min" in s:
        _line(ax_h, "truth_h_min", s.curve("truth_h_min"), color="tab:blue", lw=1.6, label="h_min, MuJoCo truth")
    _line(ax_h, "ctrl_h_min", s.curve("ctrl_h_min"), color="tab:red", lw=1.0, ls="--", label="h_min, controller")
    ax_h.set_ylabel("h_min (m/s)")
    ax_h.legend(loc="best", fontsize=8)
    for ax, applied, nominal, sym, unit in ((ax_k, "k_applied", "k_n", "k", "Nm/rad"),
                                            (ax_d, "d_applied", "d_n", "d", "Nms/rad")):
        if nominal in s:
            _line(ax, nominal, s.curve(nominal), color="grey", lw=1.0, ls=":", label=f"{sym}_n (nominal)")
        if applied in s:
            _line(ax, applied, s.curve(applied), color="tab:blue", lw=1.6, label=f"{sym}_n + Δ{sym}_n (applied)")
        ax.set_ylabel(f"{sym}_n + Δ{sym}_n ({unit})")
        ax.legend(loc="best", fontsize=8)
    ax_d.set_xlabel("t (s)")
    ax_d.set_xlim(ep.t_start, ep.t_end)
    fig.suptitle(f"Fig. 3 analog: {ep.title}")
    return fig


def distances_figure(ep: Episode) -> Figure:
    """Head-centre-to-segment distance D_i per link capsule (MuJoCo truth), its safety distance
    D_s,i = r_i + r_o dashed, the QP's active intervals shaded."""
    s = ep.plot
    n_links = s.columns("centre")
    ds = np.array([s.min("safety_distance", i) for i in range(n_links)])
    links = ep.rec.links or [f"capsule {i}" for i in range(n_links)]
    cols = 4
    rows = -(-n_links // cols)
    fig = _figure((11, 2.8 * rows + 0.9))
    axes = np.atleast_1d(fig.subplots(rows, cols, sharex=True, sharey=True)).ravel()
    top = float(np.nanmax([s.max("centre", i) for i in range(n_links)]))
    for i, ax in enumerate(axes):
        if i >= n_links:
            ax.set_visible(False)
            continue
        first = i == 0
        if ep.rec.variant == "ns_qp":  # only ns_qp applies the QP; the others only evaluate its rows
            _shade(ax, "active", ep.metrics["qp_active_intervals"], "QP constraint (34) active" if first else None)
        # per bin from its first to its last tick, between the smallest D_i and the largest D_s,i
        t0, t1, d_lo, _ = s.bins("centre", i)
        _, _, _, ds_hi = s.bins("safety_distance", i)
        below = np.repeat(d_lo < ds_hi, 2)
        ax.fill_between(np.c_[t0, t1].ravel(), np.repeat(d_lo, 2), np.repeat(ds_hi, 2), where=below,
                        color=INFEASIBLE_COLOUR, alpha=0.35, lw=0, label="D_i < D_s,i" if first else None)
        _line(ax, f"centre[{i}]", s.curve("centre", i), color="tab:blue", lw=1.4,
              label="D_i: head centre to link segment (MuJoCo truth)" if first else None)
        _line(ax, f"safety_distance[{i}]", s.curve("safety_distance", i), color="tab:red", ls="--", lw=1.0,
              label="D_s,i = r_i + r_o (safety distance)" if first else None)
        ax.set_title(f"{links[i]}\nD_s,i = {ds[i]:.3f} m, min D_i = {s.min('centre', i):.3f} m", fontsize=8)
        ax.set_ylim(0.0, 1.05 * max(top, float(ds.max())))
        ax.grid(True, alpha=0.3)
        if i % cols == 0:
            ax.set_ylabel("D_i (m)")
        if i >= n_links - cols:
            ax.set_xlabel("t (s)")
    fig.legend(loc="outside lower center", ncols=4, fontsize=8)
    fig.suptitle(f"Head-to-link distances: {ep.title}")
    return fig


def episode_order(ep: Episode) -> tuple[str, int, str]:
    """Scenario, then the variants in the order of VARIANTS, then file name."""
    order = list(VARIANTS)
    v = ep.rec.variant
    return ep.rec.scenario, order.index(v) if v in order else len(order), ep.stem


def fig4_figure(scenario: str, episodes: Sequence[Episode]) -> Figure:
    """The paper's Fig. 4: |q - q_mid| (q from /joint_states, exact while the sensor is) over t for each
    variant of a scenario; the QP-active intervals of its ns_qp recording shaded."""
    fig = _figure((8, 3.6))
    ax = fig.subplots()
    stems_per_variant = Counter(ep.rec.variant for ep in episodes)
    ns_qp = [ep for ep in episodes if ep.rec.variant == "ns_qp"]
    if len(ns_qp) == 1:  # where the method's QP acted (ambiguous with several ns_qp recordings)
        _shade(ax, "active", ns_qp[0].metrics["qp_active_intervals"], "QP constraint (34) active, NS+QP")
    for ep in sorted(episodes, key=episode_order):
        v = ep.rec.variant
        label = variant_label(v) + (f", {ep.stem}" if stems_per_variant[v] > 1 else "")
        _line(ax, f"q_mid_dist:{ep.stem}", ep.plot.curve("q_mid_dist"), color=VARIANTS.get(v, ("", None))[1], lw=1.6,
              label=label)
    ax.set_xlim(0.0, max(ep.t_end for ep in episodes))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|q - q_mid| (rad)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    ax.set_title(f"Fig. 4 analog: {scenario}, |q - q_mid| per variant")
    return fig


def _fmt(v: Any, fmt: str = "{:.3f}") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def _intervals_text(iv: Sequence[Sequence[float]], limit: int = 4) -> str:
    if not iv:
        return "none"
    parts = [f"{a:.3f}–{b:.3f} s" for a, b in iv[:limit]]
    return ", ".join(parts) + (f" (+{len(iv) - limit} more)" if len(iv) > limit else "")


def table1_markdown(episodes: Sequence[Episode]) -> str:
    """The Table I analog: per recording the highest-risk instant, D, TTC and the QP-active intervals,
    beside the paper's values."""
    lines = [
        "# Table I analog",
        "",
        "Highest-risk instant = the tick of the smallest h_min (MuJoCo truth). D is the distance from the head",
        "centre to the closest point of the link's capsule segment; *D at t* is that of the link with the",
        "smallest h at the highest-risk instant, *D_min* the smallest over the episode and the links. TTC is",
        "the surface distance over the closing speed of that link at that instant (constant relative",
        "velocity), `-` when it is not closing. Metrics recomputed from each recording by `nscbf report`.",
        "",
        "| recording | variant | t (s) | h_min (m/s) | D at t (m) | D_min (m) at (s) | TTC (s) | QP active | infeasible ticks | contacts |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: |",
        f"| paper (Table I, join boxes) | NS+QP | {PAPER['t']:.2f} | > 0 | {PAPER['d_min']:.2f} | - | "
        f"{PAPER['ttc']:.2f} | {PAPER['active'][0]:.2f}–{PAPER['active'][1]:.2f} s | - | - |",
    ]
    for ep in episodes:
        m = ep.metrics
        name = ep.stem + ("" if ep.rec.complete else " (incomplete)")
        lines.append(
            f"| {name} | {variant_label(ep.rec.variant)} | {_fmt(m['h_min_t'])} | {_fmt(m['h_min'])} | "
            f"{_fmt(m['d_at_h_min_m'])} | {_fmt(m['d_min_m'])} at {_fmt(m['d_min_t'])} | {_fmt(m['ttc_s'], '{:.2f}')} | "
            f"{_intervals_text(m['qp_active_intervals'])} | {m['qp_infeasible_ticks']} | {m['contacts']} |")
    return "\n".join(lines) + "\n"


def report(directory: str | Path, out: str | Path | None = None) -> list[Path]:
    """Writes the figures and table1.md for every recording in `directory` into `out` (default
    DIRECTORY/report); returns the written files. ReportError / RecordingError on bad input."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ReportError(f"{directory}: no such folder")
    files = sorted(directory.glob("*.mcap"))
    if not files:
        raise ReportError(f"{directory}: no recordings (*.mcap) in it")
    episodes = sorted((load_episode(f) for f in files), key=episode_order)
    for ep in episodes:
        if not ep.rec.complete:
            print(f"nscbf: warning: {ep.rec.path}: {ep.rec.problem}; using its first {ep.ticks} "
                  "ticks", file=sys.stderr)
    out_dir = Path(out) if out is not None else directory / "report"
    if out_dir.exists() and not out_dir.is_dir():
        raise ReportError(f"--out: {out_dir} exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)

    written: list[Path] = []

    def save(fig: Figure, name: str) -> None:
        path = out_dir / name
        fig.savefig(path)
        written.append(path)

    by_scenario: dict[str, list[Episode]] = {}
    for ep in episodes:
        by_scenario.setdefault(ep.rec.scenario, []).append(ep)
        if ep.rec.variant == "ns_qp":
            save(fig3_figure(ep), f"{ep.stem}-fig3.png")
        save(distances_figure(ep), f"{ep.stem}-distances.png")
    for scenario, eps in by_scenario.items():
        save(fig4_figure(scenario, eps), f"{scenario}-fig4.png")
    table = out_dir / "table1.md"
    table.write_text(table1_markdown(episodes), encoding="utf-8")
    written.append(table)
    return written


REPORT_DESCRIPTION = __doc__.split("\n", 2)[2].split("\nHow:", 1)[0].strip()


def add_report_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `report` to the nscbf command's subparsers."""
    p = subparsers.add_parser("report", help="draw the paper's figures and Table I from recordings",
                              description="Draw the paper's Fig. 3, Fig. 4, per-link distances and a Table I "
                                          "analog from the recordings in DIR.\n\n" + REPORT_DESCRIPTION,
                              epilog="exit codes: 0 written; 2 bad input (DIR missing, no recordings, "
                                     "unreadable recording).",
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", metavar="DIR", help="folder with recordings (*.mcap), e.g. recordings")
    p.add_argument("--out", metavar="OUTDIR", default=None, help="output folder (default: DIR/report)")
    p.set_defaults(func=cmd_report)
    return p


def cmd_report(args: argparse.Namespace) -> int:
    """Runs the report; prints the written files; exit code 0, or 2 with a message on bad input."""
    try:
        written = report(args.dir, args.out)
    except NscbfError as e:  # ReportError, RecordingError, ScenarioError (fallback scenario file)
        print(f"nscbf: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for path in written:
        print(f"wrote {path}")
    return EXIT_OK
