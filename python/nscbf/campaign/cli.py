"""`nscbf campaign ...`: sample, run, report, replay, search (docs/campaigns.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from nscbf.errors import ScenarioError

DESCRIPTION = """\
Campaigns: a family file (TOML: a base scenario, distributions over its keys, generators for start
postures, tasks and head approaches) describes thousands of episodes; episode i depends only on the
family file, its seed and i. Run them on all cores or on a Ray cluster, read the safety report with
confidence intervals, search for the worst case, and replay any episode to MCAP. See docs/campaigns.md."""

EPILOG = """\
exit codes: 0 success; 1 episodes failed, or `report --check` found a rate out of bounds; 2 bad input
(family file, key or argument; nothing written); 130 interrupted (run the same command to resume)."""


def add_campaign_parser(sub: Any) -> None:
    p = sub.add_parser("campaign", help="randomized campaigns: sample, run, report, replay, search",
                       description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    csub = p.add_subparsers(title="campaign commands", metavar="COMMAND", parser_class=type(p))
    csub.required = True

    s = csub.add_parser("sample", help="print episode I of a family as a scenario file",
                        description="Print episode I of FAMILY as an ordinary scenario file (TOML) that `nscbf run` "
                                    "accepts. With --out the file is written there and robot.urdf is relative to "
                                    "it; on stdout robot.urdf is an absolute path.")
    s.add_argument("family", metavar="FAMILY", help="family file, e.g. scenarios/families/assembly_cell.toml")
    s.add_argument("--index", type=int, default=0, metavar="I", help="episode index (default 0)")
    s.add_argument("--out", metavar="FILE", help="write the scenario to FILE instead of stdout")
    s.add_argument("--params", action="store_true", help="print the sampled parameters and rejection counts "
                   "(to stderr) as well")
    s.set_defaults(func=_cmd_sample)

    r = csub.add_parser("run", help="run N episodes of a family per variant into DIR/results.parquet",
                        description="Run episodes 0..N-1 of FAMILY for each variant, metrics only (no MCAP),\n"
                                    "into DIR/results.parquet (one row per episode x variant: index, sampled\n"
                                    "parameters, every metric, error). The table is rewritten every few seconds;\n"
                                    "a killed or interrupted (Ctrl-C, SIGTERM) campaign resumes with the same\n"
                                    "command and runs only the missing rows (a larger N extends it).",
                        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("family", metavar="FAMILY", help="family file")
    r.add_argument("--episodes", type=int, required=True, metavar="N", help="episodes per variant")
    r.add_argument("--variants", default="ns_qp,no_qp", metavar="V,V",
                   help="comma-separated, from ns_qp, no_qp, no_ns (default: ns_qp,no_qp)")
    backend = r.add_mutually_exclusive_group()
    backend.add_argument("--workers", type=int, metavar="K",
                         help="local worker processes (default: the number of cores)")
    backend.add_argument("--ray", metavar="ADDRESS",
                         help="run on Ray: 'local' starts Ray on this machine, anything else joins that cluster "
                              "('auto', 'HOST:6379', 'ray://HOST:10001')")
    r.add_argument("--ray-cpus", type=int, metavar="K", help="with --ray local: the CPUs it may use (default: all)")
    r.add_argument("--out", required=True, metavar="DIR", help="campaign folder (created; resumed if it exists)")
    r.add_argument("--record", metavar="WHAT", default=None,
                   help="MCAP recordings into DIR/recordings: 'worst:K' the K worst episodes (lowest h_min) after "
                        "the run, 'all' every episode (default: none)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_run)

    rp = csub.add_parser("replay", help="record one episode of a campaign to MCAP",
                         description="Re-run episode I of the campaign in DIR for variant V with recording: "
                                     "REC/<family>-<index>-<variant>.mcap and .metrics.json.")
    rp.add_argument("dir", metavar="DIR", help="campaign folder")
    rp.add_argument("--index", type=int, required=True, metavar="I")
    rp.add_argument("--variant", default="ns_qp", choices=["ns_qp", "no_qp", "no_ns"])
    rp.add_argument("--out", default="recordings", metavar="REC", help="output folder (default: recordings)")
    rp.set_defaults(func=_cmd_replay)

    for add in EXTRA_SUBCOMMANDS:
        add(csub)


def _add_report(csub: Any) -> None:
    from nscbf.campaign.report import add_report_parser

    add_report_parser(csub)


def _add_search(csub: Any) -> None:
    from nscbf.campaign.search import add_search_parser

    add_search_parser(csub)


#: further `campaign` subcommands, each adds its own subparser
EXTRA_SUBCOMMANDS: list[Any] = [_add_report, _add_search]


def _cmd_sample(args: argparse.Namespace) -> int:
    from nscbf.campaign import family as fam

    family = fam.load(args.family)
    smp = fam.sample(family, args.index)
    if args.out:
        out = Path(args.out)
        if out.is_dir():
            raise ScenarioError(f"--out: {out} is a folder; give a file name")
        from nscbf.campaign.store import _atomic_write

        out.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(out, smp.toml(urdf_relative_to=out.resolve().parent).encode())
    else:
        sys.stdout.write(smp.toml())
    if args.params:
        for k, v in {**smp.params, **{f"rejections.{k}": v for k, v in smp.rejections.items()}}.items():
            print(f"{k} = {v}", file=sys.stderr)
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from nscbf.campaign.engine import parse_variants, run_campaign

    if args.ray_cpus is not None and args.ray != "local":
        raise ScenarioError("--ray-cpus: only with --ray local")
    variants = parse_variants(args.variants)
    res = run_campaign(args.family, args.episodes, variants, args.out, workers=args.workers if args.workers is not None else args.ray_cpus,
                       ray=args.ray, record=args.record, progress=not args.quiet)
    print(f"{res['rows']} rows in {res['path']} ({res['ran']} of {res['total']} episodes run now, "
          f"{res['wall_s']:.1f} s, {res['failed']} failed rows)")
    if res["interrupted"]:
        print("nscbf: interrupted: run the same command to resume", file=sys.stderr)
        return 130
    return 1 if res["failed"] else 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from nscbf.campaign.engine import replay

    res = replay(args.dir, args.index, args.variant, args.out)
    print(f"wrote {res.mcap_path} and {res.metrics_path}")
    if res.error:
        print(f"nscbf: error: episode failed: {res.error}", file=sys.stderr)
        return 1
    return 0
