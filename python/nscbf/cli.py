"""The `nscbf` command (also `python -m nscbf`).

Exit codes: 0 success, 1 an episode failed (the recording ends with an error /log entry), 2 bad input
(scenario file, key or argument; nothing is written). Errors go to stderr as `nscbf: error: ...`.
Subcommands: run, check (the regression gate), report (figures from recordings), recover (rebuild a
killed run's recording), campaign (randomized families: sample, run, report, replay, search).
"""

from __future__ import annotations

import argparse
import signal
import sys
from typing import Any, Callable, NoReturn, Sequence

from nscbf.errors import ScenarioError
from nscbf.signals import signals_deferred

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2

DESCRIPTION = """\
nscbf: a MuJoCo-in-the-loop testbed for null-space compliance variation with safety control barrier
functions (SCBF) on a 7-DoF Franka Panda. A scenario file (TOML) scripts the robot's Cartesian task
and the people beside it (a head, or whole bodies of spheres and capsules, seen through a simulated
tracker); the Rust controller runs at 1 kHz against the MuJoCo plant and every episode is recorded to
MCAP (open it in Foxglove) with ground-truth metrics in JSON."""

EPILOG = """\
exit codes: 0 success, 1 an episode failed or `check` found a metric out of bounds, 2 bad input
(file, key or argument), 130/143/129 interrupted by SIGINT (Ctrl-C)/SIGTERM/SIGHUP.
Run `nscbf run --help` for what a run writes."""

RUN_DESCRIPTION = """\
Run a scenario closed-loop and record it.

Writes, for one variant:
  DIR/<name>.mcap           the recording: /tf, /models (the Panda's meshes), /scene, /joint_states,
                            /controller, /safety, /truth, /log, /metrics; the URDF and the scenario
                            attached (open it in Foxglove)
  DIR/<name>.metrics.json   metrics on MuJoCo's true state (h_min, d_min_m, ttc_s, qp_active_intervals, ...)
and for --variant all, DIR/<name>-<variant>.mcap and DIR/<name>-<variant>.metrics.json for each of
no_qp, ns_qp and no_ns, plus main_task_deviation_m/_rad of each against no_qp.
<name> is the scenario's [scenario] name. Existing files of the same name are replaced: the old metrics
file is removed at the start, the recording is written as DIR/<name>.mcap.partial and renamed once
complete (a killed run leaves the .partial file, at most 100 ms of simulated time short: see
`nscbf recover`).

Variants: ns_qp = the method (safety QP varies null-space stiffness and damping); no_qp = constant
null-space stiffness and damping; no_ns = no null-space torque at all."""

RUN_EPILOG = """\
exit codes: 0 every episode ran to its end; 1 an episode failed (instability, bad torque, controller
error: the recording ends with an error /log entry and the metrics file has an "error" key);
2 bad input (unreadable or invalid scenario, unknown key, q0 outside the joint limits, bad
controller setting, bad argument, an --out folder that cannot be written or holds a folder named like
an output file), reported before anything is written. A recording that cannot be written during the
episode (disk full) is exit 1, with the error in the metrics file when it can still be written.
Ctrl-C, SIGTERM or SIGHUP end the episode with complete files ("error": "interrupted" in the metrics)
and exit 130, 143 or 129."""


class _Parser(argparse.ArgumentParser):
    """argparse with errors as `nscbf: error: ...` (exit 2), whatever the subcommand."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"nscbf: error: {message}\n")
        self.print_usage(sys.stderr)
        self.exit(EXIT_BAD_INPUT)


def _add_run(sub: Any) -> None:
    p = sub.add_parser("run", help="run a scenario and record it (MCAP + metrics JSON)",
                       description=RUN_DESCRIPTION, epilog=RUN_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", metavar="SCENARIO", help="scenario file (TOML), e.g. scenarios/join_boxes.toml")
    p.add_argument("--out", metavar="DIR", default="recordings",
                   help="output folder, created if missing (default: recordings)")
    p.add_argument("--variant", choices=["ns_qp", "no_qp", "no_ns", "all"], default="ns_qp",
                   help="controller variant, or all three (default: ns_qp)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary table")
    live = p.add_argument_group("live view", "serve the episode on a Foxglove WebSocket server while it is "
                                "recorded (Foxglove: Open connection > Foxglove WebSocket, ws://HOST:PORT)")
    live.add_argument("--live", action="store_true", help="serve the channels live, paced to real time x --speed")
    live.add_argument("--host", default="127.0.0.1",
                      help="address to listen on (default: 127.0.0.1, this machine only; 0.0.0.0 opens it to the "
                           "network)")
    live.add_argument("--port", type=int, default=8765, help="port (default: 8765; 0: any free port)")
    live.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second (default: 1.0)")
    p.set_defaults(func=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from nscbf.runner import Live, run

    live = None
    if args.live:
        if not (0 <= args.port <= 65535):
            raise ScenarioError(f"--port: {args.port} is not a port number (0 to 65535)")
        if not (args.speed > 0 and args.speed < float("inf")):
            raise ScenarioError(f"--speed: must be a positive number, got {args.speed}")
        live = Live(args.host, args.port, args.speed)
    results = run(args.scenario, variant=args.variant, out_dir=args.out, progress=not args.quiet, live=live,
                  keep_series=False)
    if not args.quiet:
        print(summary_table([r.metrics for r in results]))
        for r in results:
            for w in episode_warnings(r.metrics):
                print(f"warning: {r.variant}: {w}")
        for r in results:
            print(f"wrote {r.mcap_path} and {r.metrics_path}")
    failed = [r for r in results if r.error is not None]
    for r in failed:
        print(f"nscbf: error: episode {r.variant} failed: {r.error} (see {r.mcap_path})", file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_OK


#: name -> (adds the subparser). Each subparser sets `func(args) -> exit code`.
def _add_check(sub: Any) -> None:
    from nscbf.check import add_check_parser

    add_check_parser(sub)


def _add_report(sub: Any) -> None:
    from nscbf.report import add_report_parser

    add_report_parser(sub)


def _add_campaign(sub: Any) -> None:
    from nscbf.campaign.cli import add_campaign_parser

    add_campaign_parser(sub)


def _add_recover(sub: Any) -> None:
    from nscbf.recover import add_recover_parser

    add_recover_parser(sub)


SUBCOMMANDS: dict[str, Callable[[Any], None]] = {"run": _add_run, "check": _add_check, "report": _add_report,
                                                 "recover": _add_recover,
                                                  "campaign": _add_campaign}

SUMMARY_COLUMNS = (
    ("variant", "variant", "{}"),
    ("steps", "steps", "{}"),
    ("wall_s", "wall s", "{:.2f}"),
    ("task_error_max_m", "task err max mm", "mm"),
    ("q_mid_dist_max", "|q-q_mid| max", "{:.3f}"),
    ("h_min", "h_min", "{:.3f}"),
    ("h_min_t", "at s", "{:.3f}"),
    ("d_min_m", "D_min m", "{:.3f}"),
    ("ttc_s", "TTC s", "ttc"),
    ("qp_infeasible_ticks", "infeasible", "{}"),
    ("contacts", "contacts", "{}"),
    ("main_task_deviation_m", "dev mm", "mm"),
)


#: A time-to-collision beyond this horizon (s) is shown as "–": nothing is closing in that matters.
TTC_HORIZON_S = 10.0


def episode_warnings(m: dict[str, Any]) -> list[str]:
    """What the user must not miss in one episode's metrics (docs/metrics.md): speed and position limit
    violations, reflexes, the speed guard acting, unrestored stiffness, time in the fallback, a flagged
    main-task deviation, contacts."""
    out = []
    dt = m["duration_s"] / m["steps"] if m.get("steps") else 0.0
    if m.get("qd_limit_violation_ticks"):
        out.append(f"joint speed above the Panda's limit on {m['qd_limit_violation_ticks']} ticks "
                   f"(up to {m['qd_limit_ratio_max']:.2f} x qd_max; {m.get('speed_reflex_events', 0)} reflex events)")
    if m.get("speed_guard_ticks"):
        out.append(f"the speed guard held a joint or the tip on {m['speed_guard_ticks']} ticks ({m['speed_guard_ticks'] * dt:.3f} s): "
                   "the laws asked for more speed than the guard's limits (or a joint neared its position limit), "
                   "and the task lagged instead")
    if m.get("tip_angular_speed_violation_ticks"):
        out.append(f"tip turning faster than 2.5 rad/s on {m['tip_angular_speed_violation_ticks']} ticks "
                   f"(up to {m['tip_angular_speed_max_rad_s']:.2f} rad/s)")
    if m.get("q_limit_violation_ticks"):
        out.append(f"a joint beyond its position limit (in the mechanical stop) on {m['q_limit_violation_ticks']} ticks "
                   f"(by up to {-m['q_limit_margin_min_rad']:.4f} rad at t = {m['q_limit_margin_min_t']:.3f} s; "
                   "the Panda's reflex would stop the robot)")
    if m.get("tip_speed_violation_ticks"):
        out.append(f"tip speed above 1.7 m/s on {m['tip_speed_violation_ticks']} ticks "
                   f"(up to {m['tip_speed_max_m_s']:.2f} m/s)")
    if "stiffness_restored_t" in m and m["stiffness_restored_t"] is None:
        k = m.get("k_n_final_ratio")
        out.append("null-space stiffness not restored by the end" + (f" (k at {100 * k:.0f} % of nominal)" if k is not None else ""))
    if m.get("fallback_ticks"):
        out.append(f"the QP's fallback acted for {m['fallback_ticks'] * dt:.3f} s ({m['fallback_ticks']} ticks)")
    if m.get("main_task_flag"):
        out.append(f"main task deviated {1000 * m['main_task_deviation_m']:.1f} mm from no_qp at "
                   f"t = {m['main_task_deviation_t']:.3f} s (cause: {m['main_task_flag']})")
    if m.get("contacts"):
        out.append(f"head-robot contact on {m['contacts']} ticks")
    return out


def summary_table(rows: Sequence[dict[str, Any]]) -> str:
    """A fixed-width table of the main metrics, one row per episode."""
    header = [title for _, title, _ in SUMMARY_COLUMNS]
    body = []
    for m in rows:
        cells = []
        for key, _, fmt in SUMMARY_COLUMNS:
            v = m.get(key)
            if v is None or (fmt == "ttc" and v > TTC_HORIZON_S):
                cells.append("–")
            elif fmt == "ttc":
                cells.append(f"{v:.2f}")
            elif fmt == "mm":
                cells.append(f"{1000 * v:.3f}")
            else:
                cells.append(fmt.format(v))
        body.append(cells)
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in [header, *body]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nscbf", description=DESCRIPTION, epilog=EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for add in SUBCOMMANDS.values():
        add(sub)
    return parser


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP (what `timeout`, CI and schedulers send, or a closed terminal), raised like Ctrl-C
    so that an episode ends the same way: a complete recording and metrics with "error": "interrupted"."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, frame: object) -> None:
    raise Interrupted(signum)


def _install_signal_handlers() -> None:
    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), _raise_interrupted)
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return  # e.g. a background job: keep ignoring Ctrl-C as the shell asked
    signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (console script `nscbf`, and `python -m nscbf`). An interrupt at
    any point (Ctrl-C, SIGTERM, SIGHUP) prints one line and exits 128 + the signal's number (130, 143,
    129), after the episode running has completed its files."""
    try:
        _install_signal_handlers()
        with signals_deferred():  # the subcommands import MuJoCo, which a Ctrl-C would break mid-import
            parser = build_parser()
        args = parser.parse_args(argv)
        return int(args.func(args))
    except ScenarioError as e:
        print(f"nscbf: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:  # an output that failed after the checks (e.g. the disk filled up)
        print(f"nscbf: error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt as e:
        signum = getattr(e, "signum", signal.SIGINT)
        print(f"nscbf: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
        return 128 + int(signum)


if __name__ == "__main__":
    sys.exit(main())
