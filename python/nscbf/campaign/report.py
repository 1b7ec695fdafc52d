"""`nscbf campaign report DIR [--check]`: DIR/summary.md and figures (rates.png, distributions.png,
paired.png) from DIR/results.parquet alone; with --check, the family's [expect] conditions on rates
decide the exit code (1 when one fails), so that a small campaign can gate CI."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from nscbf import scenario as scn
from nscbf.campaign import stats
from nscbf.campaign.store import read
from nscbf.check import Condition, Row, table

SUMMARY = "summary.md"
TTC_HORIZON_S = 10.0  # TTC beyond this (or none: not closing) is shown at the horizon
#: distributions shown: row key -> (label, scale to display units)
DISTRIBUTIONS: dict[str, tuple[str, float]] = {
    "h_min": ("h_min (m/s)", 1.0),
    "d_min_m": ("D_min (m)", 1.0),
    "ttc_s": (f"TTC at the h_min instant (s, capped at {TTC_HORIZON_S:g})", 1.0),
    "main_task_deviation_m": ("main-task deviation vs no_qp (mm)", 1000.0),
    "qp_active_s": ("QP-active time (s)", 1.0),
    "qp_infeasible_s": ("QP-infeasible time (s)", 1.0),
}
WORST_SHOWN = 5
#: quantities measured against no_qp: not shown for no_qp itself (always 0)
AGAINST_NO_QP = {"main_task_deviation_m"}


def _value(r: Mapping[str, Any], key: str) -> float | None:
    if key == "qp_infeasible_s":
        if r.get("qp_infeasible_ticks") is None or not r.get("steps"):
            return None
        return r["qp_infeasible_ticks"] * r["duration_s"] / r["steps"]
    v = r.get(key)
    if key == "ttc_s":
        return TTC_HORIZON_S if v is None or v > TTC_HORIZON_S else float(v)
    return None if v is None else float(v)


def _variants(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    present = {r["variant"] for r in rows}
    return [v for v in scn.VARIANTS if v in present]


def _pct(k: int, n: int) -> str:
    if n == 0:
        return "–"
    lo, hi = stats.wilson(k, n)
    return f"{k}/{n} = {100 * k / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def check_rows(family_name: str, expect: Mapping[str, Mapping[str, str]], rows: Sequence[Mapping[str, Any]],
               where: str) -> list[Row]:
    """One row per [expect.<variant>] condition, on the rate (fraction) of that variant's episodes."""
    out = []
    for variant, conds in expect.items():
        r = stats.rates(rows, variant)
        for name, text in conds.items():
            cond = Condition.parse(text, f"{where}: expect.{variant}.{name}")
            if name not in r or r[name][1] == 0:
                out.append(Row(family_name, variant, name, str(cond), "no episodes", "", False))
                continue
            k, n = r[name]
            rate = k / n
            out.append(Row(family_name, variant, name, str(cond), f"{rate:.4g} ({k}/{n})",
                           "" if cond.value is None else f"{rate - cond.value:.4g}", cond.holds(rate)))
    return out


def replay_command(out_dir: Path, index: int, variant: str) -> str:
    d = shlex.quote(str(out_dir))
    return f"nscbf campaign replay {d} --index {index} --variant {variant} --out {d}/recordings"


def write_report(out_dir: Path) -> tuple[Path, list[Row]]:
    """Writes DIR/summary.md and the figures; returns (summary path, [expect] rows)."""
    from nscbf.campaign.engine import load_campaign_family

    meta, rows = read(out_dir)
    family = load_campaign_family(out_dir)
    variants = _variants(rows)
    indices = sorted({r["index"] for r in rows})
    lines = [f"# Campaign `{family.name}`", "",
             f"{len(indices)} episodes x {len(variants)} variants ({', '.join(variants)}), {len(rows)} rows; "
             f"family `{meta.get('family_path')}` (sha256 {str(meta.get('family_sha256'))[:12]}, seed "
             f"{meta.get('family_seed')}); nscbf {meta.get('nscbf')} at commit `{meta.get('commit')}`.",
             f"Written by `nscbf campaign report {out_dir}` from `results.parquet` alone.", ""]

    lines += ["## Rates per variant (Wilson 95 % intervals)", "",
              "Each cell: episodes with the event / episodes that ran = rate [95 % interval], in percent.", "",
              "| event | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    per_variant = {v: stats.rates(rows, v) for v in variants}
    for name, (what, _) in stats.RATES.items():
        lines.append(f"| {what} (`{name}`) | " + " | ".join(_pct(*per_variant[v][name]) for v in variants) + " |")
    lines.append("| episode failed (`failed`) | " + " | ".join(_pct(*per_variant[v]["failed"]) for v in variants) + " |")
    lines.append("")

    paired = None
    if "ns_qp" in variants and "no_qp" in variants:
        paired = stats.paired_counts(rows)
        n = paired["n"]
        lines += ["## Paired: ns_qp against no_qp, per episode", "",
                  f"{n} episodes where both ran. Better = ns_qp larger (safer) by more than the tie band "
                  f"(h_min {stats.H_TIE} m/s, D_min {1000 * stats.D_TIE:g} mm); p: two-sided exact sign test "
                  "on better against worse (ties left out).", "",
                  "| metric | better | worse | same | sign test p |", "|---|---|---|---|---|"]
        for metric, label in (("h_min", "h_min"), ("d_min_m", "D_min")):
            c = paired[metric]
            lines.append(f"| {label} | {c['better']} | {c['worse']} | {c['same']} | {c['p']:.3g} |")
        lines += ["", f"Worse on both h_min and D_min (`worse_than_no_qp`): {_pct(paired['worse_both'], n)}.", ""]

    lines += ["## Distributions", "", "![distributions](distributions.png)", "",
              "| quantity | variant | min | 5 % | median | 95 % | max |", "|---|---|---|---|---|---|---|"]
    for key, (label, scale) in DISTRIBUTIONS.items():
        for v in variants:
            xs = np.array([x for r in stats.ok_rows(rows, v) if (x := _value(r, key)) is not None]) * scale
            if xs.size == 0 or (v == "no_qp" and key in AGAINST_NO_QP):
                continue
            q = np.percentile(xs, [0, 5, 50, 95, 100])
            lines.append(f"| {label} | {v} | " + " | ".join(f"{x:.3g}" for x in q) + " |")
    lines += ["", "![rates](rates.png)", ""]
    if paired is not None:
        lines += ["![paired](paired.png)", ""]

    lines += ["## Worst episodes", "", "Replay any of them to MCAP with the command beside it (open it in Foxglove).", ""]
    for title, key, variant, reverse in (("lowest h_min", "h_min", variants[0] if "ns_qp" not in variants else "ns_qp", False),
                                         ("largest main-task deviation", "main_task_deviation_m", "ns_qp", True)):
        cand = [r for r in stats.ok_rows(rows, variant) if r.get(key) is not None]
        cand.sort(key=lambda r: r[key], reverse=reverse)
        if not cand:
            continue
        lines += [f"### {variant}: {title}", "", "| index | h_min | D_min m | dev mm | contacts | replay |",
                  "|---|---|---|---|---|---|"]
        for r in cand[:WORST_SHOWN]:
            dev = r.get("main_task_deviation_m")
            lines.append(f"| {r['index']} | {r['h_min']:.3f} | {r['d_min_m']:.3f} | "
                         f"{'–' if dev is None else f'{1000 * dev:.2f}'} | {r['contacts']} | "
                         f"`{replay_command(out_dir, r['index'], variant)}` |")
        lines.append("")
    if paired is not None:
        gaps = sorted(stats.pairs(rows), key=lambda p: p[0]["h_min"] - p[1]["h_min"])
        lines += ["### ns_qp against no_qp: largest h_min gap (ns_qp worse)", "",
                  "| index | h_min ns_qp | h_min no_qp | gap | D_min gap mm | replay |", "|---|---|---|---|---|---|"]
        for a, b in gaps[:WORST_SHOWN]:
            lines.append(f"| {a['index']} | {a['h_min']:.3f} | {b['h_min']:.3f} | {a['h_min'] - b['h_min']:.3f} | "
                         f"{1000 * (a['d_min_m'] - b['d_min_m']):.1f} | `{replay_command(out_dir, a['index'], 'ns_qp')}` |")
        lines.append("")

    failed = [r for r in rows if r.get("error")]
    if failed:
        lines += ["## Failed episodes", "", "| index | variant | error |", "|---|---|---|"]
        lines += [f"| {r['index']} | {r['variant']} | {str(r['error'])[:200]} |" for r in failed[:20]]
        lines += ["", f"({len(failed)} failed rows in all)" if len(failed) > 20 else "", ""]

    rej = sorted({k for r in rows for k in r if k.startswith("reject.")})
    if rej:
        by_index = {r["index"]: r for r in rows}
        lines += ["## Generator rejections", "", "Samples the generators drew and rejected before the one used "
                  "(unreachable task, head path under the table or starting inside the robot, timeline too long).", "",
                  "| generator | rejected in all | per episode (mean) | episodes with any |", "|---|---|---|---|"]
        for k in rej:
            xs = [by_index[i].get(k) or 0 for i in by_index]
            lines.append(f"| {k.split('.', 1)[1]} | {sum(xs)} | {np.mean(xs):.2f} | {sum(1 for x in xs if x)} |")
        lines.append("")

    expect_rows = check_rows(family.name, family.expect, rows, str(out_dir / "family.toml"))
    if expect_rows:
        lines += ["## Expectations (`[expect]` of the family, `report --check`)", "", "```",
                  table(expect_rows), "```", ""]

    _figures(out_dir, rows, variants, per_variant, paired)
    path = out_dir / SUMMARY
    path.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
    return path, expect_rows


def _figures(out_dir: Path, rows: Sequence[Mapping[str, Any]], variants: list[str],
             per_variant: dict[str, dict[str, tuple[int, int]]], paired: dict[str, Any] | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"ns_qp": "tab:blue", "no_qp": "tab:orange", "no_ns": "tab:green"}
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    for ax, (key, (label, scale)) in zip(axes.flat, DISTRIBUTIONS.items()):
        data = {v: np.array([x for r in stats.ok_rows(rows, v) if (x := _value(r, key)) is not None]) * scale
                for v in variants if not (v == "no_qp" and key in AGAINST_NO_QP)}
        allx = np.concatenate([d for d in data.values() if d.size] or [np.zeros(1)])
        bins = np.linspace(allx.min(), allx.max() if allx.max() > allx.min() else allx.min() + 1, 40)
        for v, xs in data.items():
            if xs.size:
                ax.hist(xs, bins=bins, histtype="step", linewidth=1.5, color=colours[v], label=f"{v} (n={xs.size})")
        if key == "h_min":
            ax.axvline(0.0, color="k", linewidth=0.8, linestyle="--")
        ax.set_xlabel(label)
        ax.set_ylabel("episodes")
        ax.legend(fontsize=8)
    fig.suptitle("Distributions over the campaign's episodes")
    fig.tight_layout()
    fig.savefig(out_dir / "distributions.png", dpi=90)
    plt.close(fig)

    names = [n for n in (*stats.RATES, "worse_than_no_qp", "failed") if any(n in per_variant[v] for v in variants)]
    fig, ax = plt.subplots(figsize=(11, 0.45 * len(names) * len(variants) + 1.5))
    y = 0.0
    ticks, labels = [], []
    for name in names:
        for v in variants:
            if name not in per_variant[v]:
                continue
            k, n = per_variant[v][name]
            if n == 0:
                continue
            lo, hi = stats.wilson(k, n)
            ax.barh(y, 100 * k / n, color=colours[v], height=0.8)
            ax.errorbar(100 * k / n, y, xerr=[[max(0.0, 100 * (k / n - lo))], [max(0.0, 100 * (hi - k / n))]], color="k", capsize=3)
            ticks.append(y)
            labels.append(f"{name} · {v}")
            y += 1
        y += 0.6
    ax.set_yticks(ticks, labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("episodes (%), with Wilson 95 % intervals")
    ax.set_title("Event rates per variant")
    fig.tight_layout()
    fig.savefig(out_dir / "rates.png", dpi=90)
    plt.close(fig)

    if paired is None:
        return
    ps = stats.pairs(rows)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, (key, label, tie) in zip(axes, (("h_min", "h_min (m/s)", stats.H_TIE), ("d_min_m", "D_min (m)", stats.D_TIE))):
        a = np.array([p[0][key] for p in ps])
        b = np.array([p[1][key] for p in ps])
        worse = a < b - tie
        better = a > b + tie
        ax.scatter(b[~worse & ~better], a[~worse & ~better], s=8, color="0.6", label=f"same ({np.sum(~worse & ~better)})")
        ax.scatter(b[better], a[better], s=8, color="tab:blue", label=f"ns_qp better ({np.sum(better)})")
        ax.scatter(b[worse], a[worse], s=10, color="tab:red", label=f"ns_qp worse ({np.sum(worse)})")
        lo, hi = (float(min(a.min(), b.min())), float(max(a.max(), b.max()))) if a.size else (0.0, 1.0)
        ax.plot([lo, hi], [lo, hi], color="k", linewidth=0.8)
        ax.set_xlabel(f"no_qp {label}")
        ax.set_ylabel(f"ns_qp {label}")
        ax.legend(fontsize=8)
        ax.set_title(f"{label}: each point one episode")
    fig.tight_layout()
    fig.savefig(out_dir / "paired.png", dpi=90)
    plt.close(fig)


def add_report_parser(csub: Any) -> None:
    p = csub.add_parser("report", help="summary.md and figures of a campaign; --check gates on [expect]",
                        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                        epilog="exit codes: 0 written (and with --check every [expect] condition holds); 1 with "
                               "--check a condition fails; 2 bad input (no campaign in DIR).")
    p.add_argument("dir", metavar="DIR", help="campaign folder (nscbf campaign run --out DIR)")
    p.add_argument("--check", action="store_true",
                   help="apply the family's [expect.<variant>] conditions on rates; exit 1 if one fails")
    p.set_defaults(func=_cmd_report)


def _cmd_report(args: argparse.Namespace) -> int:
    path, rows = write_report(Path(args.dir))
    print(f"wrote {path} and its figures")
    if args.check:
        if not rows:
            print("no [expect] conditions in the family: nothing to check")
            return 0
        print(table(rows))
        failed = [r for r in rows if not r.ok]
        print(f"\n{len(rows) - len(failed)} passed, {len(failed)} failed")
        return 1 if failed else 0
    return 0

