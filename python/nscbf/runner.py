"""Runs episodes: scenario -> native controller + MuJoCo plant in the loop -> MCAP recording + metrics.

Per tick k (t = k dt):
  1. head reference from the script; `plant.begin_tick` moves the mocap head and runs mj_step1
  2. the sensor reads q, qd (exact for now: `Sensor` is the seam for noise and latency)
  3. tau = controller.step(t, q, qd, task reference, obstacles)
  4. ground truth from MuJoCo at the same state (distances, closing speeds, contacts, true tip pose)
  5. recorder: /joint_states, /controller, /safety every tick, /tf and /scene every 10 ms, /truth every
     tick, /log on QP activation, deactivation and infeasibility
  6. plant.step(tau): mj_step2 integrates to t + dt (PlantError on any MuJoCo warning)

All input is checked (scenario, URDF, q0, controller settings, variant, output folder) before any file is
written. The output lifecycle of an episode <stem>:
  - the previous run's <stem>.metrics.json is removed first (it must never sit beside a newer recording);
  - the recording is written as <stem>.mcap.partial (the URDF and the scenario as attachments, chunks
    written out at least every 100 ms of simulated time), a final /metrics message, then it is renamed
    to <stem>.mcap once complete: a <stem>.mcap is always a complete file, a .partial one a killed run
    (`nscbf recover` rebuilds it);
  - then <stem>.metrics.json, atomically (temporary file + rename).
An interrupt (Ctrl-C, or SIGTERM/SIGHUP through the CLI) ends the episode the same way, with
"error": "interrupted", and is raised again once the files are complete.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import mujoco
import numpy as np
from tqdm import tqdm

import nscbf
from nscbf import scenario as scn
from nscbf import visuals
from nscbf.errors import EpisodeError, PlantError, ScenarioError
from nscbf.metrics import barrier, compute_metrics, json_ready, main_task_deviation
from nscbf.recording import PARTIAL_SUFFIX
from nscbf.signals import signals_deferred
from nscbf.plant import BoxGeom, Plant
from nscbf.trajectory import Trajectory, quat_from_matrix, quat_from_rpy

#: `--variant all` runs no_qp first so that the others' main-task deviation can be computed against it.
ALL_ORDER = ("no_qp", "ns_qp", "no_ns")
VISUAL_RATE_HZ = 100
#: With --live, the loop waits for the wall clock every this many ticks (10 ms at 1 kHz).
LIVE_PACE_EVERY = 10

class Sensor:
    """What the controller sees of the joint state. Exact for now; the seam for noise and latency."""

    def read(self, t: float, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return q, qd


@dataclass
class EpisodeResult:
    """One episode: where it was written, its metrics, and the per-tick series they came from."""

    variant: str
    mcap_path: Path | None  # None when the episode ran with record=False
    metrics_path: Path | None
    metrics: dict[str, Any]
    series: dict[str, np.ndarray] = field(repr=False)
    error: str | None = None


@dataclass(frozen=True)
class Prepared:
    """Everything checked before any file is written."""

    scenario: scn.Scenario
    variants: tuple[str, ...]
    out_dir: Path


def prepare(scenario_path: str | Path, variant: str, out_dir: str | Path) -> Prepared:
    """Validates the scenario (file, URDF, q0, controller settings for each variant) and the output
    folder; raises ScenarioError on bad input. Writes nothing."""
    if variant != "all" and variant not in scn.VARIANTS:
        raise ScenarioError(f"--variant: unknown variant {variant!r} (choose from {', '.join(scn.VARIANTS)}, all)")
    sc = scn.load(scenario_path)
    variants = ALL_ORDER if variant == "all" else (variant,)
    for v in variants:
        episode_parts(sc, v)
    out = Path(out_dir)
    stems = [sc.name] if variant != "all" else [f"{sc.name}-{v}" for v in variants]
    check_output(out, stems)
    return Prepared(sc, variants, out)


#: what an episode named <stem> writes into the output folder
OUTPUT_SUFFIXES = (".mcap", ".metrics.json", ".mcap.partial")
#: the metrics JSON channel written last into every recording
METRICS_TOPIC = "/metrics"


def check_output(out: Path, stems: list[str]) -> None:
    """Raises ScenarioError (naming --out) unless the episodes can write their files into `out`: it is, or
    can be created as, a writable folder, and no file it would replace is a folder or another non-file.
    Writes nothing (a probe file is created and removed again in the nearest existing folder)."""
    existing = out
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        where = "exists and is not a folder" if existing == out else f"is below {existing}, which is not a folder"
        raise ScenarioError(f"--out: {out} {where}")
    try:
        with tempfile.TemporaryFile(dir=existing, prefix=".nscbf-probe-"):
            pass
    except OSError as e:
        raise ScenarioError(f"--out: {out}: cannot write into {existing}: {e.strerror or e}") from None
    for stem in stems:
        for suffix in OUTPUT_SUFFIXES:
            target = out / f"{stem}{suffix}"
            if target.exists() and not target.is_file():
                kind = "a folder" if target.is_dir() else "not a regular file"
                raise ScenarioError(f"--out: {target} is {kind}; the episode could not replace it with its output")


@dataclass(frozen=True)
class Live:
    """Serve each episode on a Foxglove WebSocket server while it is recorded, paced to real time x speed."""

    host: str = "127.0.0.1"
    port: int = 8765
    speed: float = 1.0


def run(scenario_path: str | Path, variant: str = "ns_qp", out_dir: str | Path = "recordings",
        progress: bool = True, live: Live | None = None) -> list[EpisodeResult]:
    """Runs one variant or all three; file names as documented in the CLI help."""
    prep = prepare(scenario_path, variant, out_dir)
    prep.out_dir.mkdir(parents=True, exist_ok=True)
    name = prep.scenario.name
    return run_variants(prep.scenario, prep.variants, prep.out_dir, progress=progress,
                        stem=(lambda v: name) if variant != "all" else (lambda v: f"{name}-{v}"), live=live)


def run_variants(sc: scn.Scenario, variants: Sequence[str], out_dir: str | Path | None, *, progress: bool = True,
                 stem: Callable[[str], str] | None = None, record: bool = True,
                 live: Live | None = None) -> list[EpisodeResult]:
    """Runs several variants of one scenario, no_qp first when it is among them, and gives each of the
    others its main_task_deviation_m/_rad against no_qp (0 for no_qp itself). Results come back in the
    order run (ALL_ORDER)."""
    ordered = [v for v in ALL_ORDER if v in variants]
    with_baseline = "no_qp" in ordered and len(ordered) > 1
    results: list[EpisodeResult] = []
    baseline: EpisodeResult | None = None
    for v in ordered:
        res = run_episode(sc, v, out_dir, progress=progress, stem=stem(v) if stem else None, record=record,
                          live=live)
        if with_baseline and res.error is None:
            if v == "no_qp":
                baseline = res
                dev_m, dev_rad = 0.0, 0.0
            elif baseline is not None:
                dev_m, dev_rad = main_task_deviation(res.series, baseline.series)
            else:  # no_qp failed: nothing to compare against
                results.append(res)
                continue
            res.metrics["main_task_deviation_m"] = dev_m
            res.metrics["main_task_deviation_rad"] = dev_rad
            if res.metrics_path is not None:
                write_json_atomic(res.metrics_path, res.metrics)
        results.append(res)
    return results


def task_trajectory(sc: scn.Scenario, model: Any) -> Trajectory:
    """The task: FK(q0) at t = 0, then the scenario's waypoints (a waypoint without rpy keeps the
    previous orientation)."""
    pose0 = np.asarray(model.pose(np.asarray(sc.robot.q0, dtype=float)))
    times, positions, quats = [0.0], [pose0[:3, 3]], [quat_from_matrix(pose0[:3, :3])]
    for w in sc.task:
        times.append(w.t)
        positions.append(np.asarray(w.position))
        quats.append(quat_from_rpy(w.rpy) if w.rpy is not None else quats[-1])
    return Trajectory(np.array(times), np.array(positions), np.array(quats))


def head_trajectory(sc: scn.Scenario) -> Trajectory:
    w = sc.head.waypoints
    return Trajectory(np.array([x.t for x in w]), np.array([x.position for x in w]))


def make_plant(sc: scn.Scenario, model: Any) -> Plant:
    """The MuJoCo plant of a scenario; truth is reported in the order of the model's capsules. What MuJoCo
    refuses is a ScenarioError naming the scenario file and the URDF."""
    links = [c["link"] for c in model.capsules()]
    boxes = [BoxGeom(b.name, b.position, b.size, b.rgba, b.attach) for b in sc.boxes]
    try:
        return Plant(sc.robot.urdf, sc.head.contact_radius, tip=sc.robot.tip, link_order=links, boxes=boxes,
                     timestep=sc.dt)
    except PlantError as e:
        raise ScenarioError(f"{sc.path}: robot.urdf: {e}") from None


#: Memory the per-tick series of one episode may take (they are kept whole for the metrics). Until the
#: runner streams them, a longer episode is refused up front rather than dying of a MemoryError mid-run.
SERIES_MEMORY_LIMIT_BYTES = 4 << 30


def series_bytes_per_tick(links: int) -> int:
    """What one tick costs in memory: the series (_allocate), the task's and the head's sampled references
    (14 floats each: t, position, quaternion, linear and angular velocity) and the time grid."""
    series = sum(a.nbytes for a in _allocate(1, links).values())
    return series + 2 * 8 * 14 + 8


def episode_parts(sc: scn.Scenario, variant: str) -> tuple[Any, Any, Plant]:
    """The model, controller (reset at q0) and plant of one episode: the validation every episode passes,
    through the CLI (`prepare`) and the API (`run_episode`) alike. ScenarioError naming the file and the
    key on anything the scenario asks that cannot run; nothing is written."""
    model = scn.load_model(sc)
    controller = scn.make_controller(sc, model, variant)
    try:
        controller.reset(np.asarray(sc.robot.q0, dtype=float))
    except ValueError as e:  # e.g. a q0 at which the tip Jacobian is singular
        raise ScenarioError(f"{sc.path}: robot.q0: {e}") from None
    per_tick = series_bytes_per_tick(len(model.capsules()))
    if sc.steps * per_tick > SERIES_MEMORY_LIMIT_BYTES:
        limit = SERIES_MEMORY_LIMIT_BYTES // per_tick
        raise ScenarioError(
            f"{sc.path}: scenario.duration: {sc.duration} s at scenario.control_rate_hz = {sc.control_rate_hz} is "
            f"{sc.steps} ticks; an episode keeps {per_tick} bytes per tick in memory for its metrics, so at most "
            f"{limit} ticks ({limit / sc.control_rate_hz:.0f} s at this rate) fit the "
            f"{SERIES_MEMORY_LIMIT_BYTES >> 30} GiB an episode may use")
    return model, controller, make_plant(sc, model)


def metadata(sc: scn.Scenario, variant: str, links: list[str], controller: Any, model: Any,
             safety_distance: np.ndarray) -> dict[str, dict[str, str]]:
    """MCAP metadata: the scenario (full text), versions, and every parameter the metrics need, so that a
    recording alone reproduces its metrics file."""
    settings = controller_settings(controller)
    return {
        "controller": {"settings": json.dumps(settings)},
        "metrics": {"a_br": repr(float(settings["safety"]["a_br"])),
                    "safety_distance": json.dumps(np.asarray(safety_distance).tolist()),
                    "q_mid": json.dumps(np.asarray(model.q_mid).tolist()), "dt": repr(sc.dt),
                    "tank_delta": repr(float(settings["safety"]["tank"]["delta"])),
                    "qd_max": json.dumps(np.asarray(model.qd_max).tolist())},
        "scenario": {"file": str(sc.path), "name": sc.name, "seed": str(sc.seed), "toml": sc.text,
                     "duration_s": repr(sc.duration), "control_rate_hz": str(sc.control_rate_hz)},
        "run": {"variant": variant, "nscbf": nscbf.__version__, "mujoco": mujoco.__version__,
                "numpy": np.__version__, "python": platform.python_version()},
        "truth": {"links": json.dumps(links)},
    }


def run_episode(sc: scn.Scenario, variant: str, out_dir: str | Path | None, progress: bool = True,
                stem: str | None = None, sensor: Sensor | None = None, record: bool = True,
                step_trace: Any = None, live: Live | None = None) -> EpisodeResult:
    """One closed-loop episode. Writes OUT/<stem>.mcap and OUT/<stem>.metrics.json. A failure during the
    episode is logged in the recording, stored in the result's `error` and in the metrics file
    (`error` key); it does not raise. With record=False it writes nothing (out_dir is unused) and only
    returns the metrics and series: campaigns run thousands of episodes this way. `step_trace`
    (nscbf.trace.StepTrace) collects every controller call for the Rust tick timer."""
    stem = stem or sc.name
    model, controller, plant = episode_parts(sc, variant)
    sensor = sensor or Sensor()
    links = plant.link_names
    settings = controller_settings(controller)
    a_br = float(settings["safety"]["a_br"])
    tank_delta = float(settings["safety"]["tank"]["delta"])
    r_links = np.array([c["radius"] for c in model.capsules()])
    safety_distance = r_links + sc.head.radius

    n = sc.steps
    t_grid = np.arange(n) * sc.dt
    ref = task_trajectory(sc, model).sample(t_grid)
    head = head_trajectory(sc).sample(t_grid)
    series = _allocate(n, len(links))
    series["t"][:] = t_grid
    series["ref_position"][:] = ref.position
    series["ref_quat"][:] = ref.quat

    mcap_path = metrics_path = partial_path = None
    recorder: Any = _NoRecording()
    if record:
        out_dir = Path(out_dir or ".")
        out_dir.mkdir(parents=True, exist_ok=True)
        mcap_path = out_dir / f"{stem}.mcap"
        partial_path = mcap_path.with_name(mcap_path.name + PARTIAL_SUFFIX)
        metrics_path = out_dir / f"{stem}.metrics.json"
        metrics_path.unlink(missing_ok=True)  # stale: it would describe the previous run
        recorder = nscbf.Recorder(str(partial_path), model,
                                  metadata(sc, variant, links, controller, model, safety_distance))
    obstacles = np.zeros((1, 7))
    obstacles[0, 6] = sc.head.radius
    visual_every = max(1, round(sc.control_rate_hz / VISUAL_RATE_HZ))
    error: str | None = None
    interrupted: KeyboardInterrupt | None = None
    done = 0
    prev_active = prev_infeasible = False
    wall0 = time.perf_counter()
    bar = tqdm(total=n, unit="tick", desc=f"{sc.name}/{variant}", disable=not progress or n < 2000,
               mininterval=0.5, leave=False)
    try:  # from the file's creation on, every way out completes it
        if record and live is not None:
            port = recorder.serve_live(live.host, live.port)
            print(f"nscbf: live: ws://{live.host}:{port} (Foxglove: Open connection > Foxglove WebSocket), "
                  f"{sc.name}/{variant} at {live.speed:g}x real time", file=sys.stderr, flush=True)
        if record:
            attach_inputs(recorder, sc)
            visuals.log_static_scene(recorder, sc, list(model.link_names))
        q0 = np.asarray(sc.robot.q0, dtype=float)
        plant.reset(q0, head.position[0], head.linear_velocity[0])
        controller.reset(q0)
        recorder.log(0.0, "info", f"episode start: scenario {sc.name} ({sc.path}), variant {variant}, "
                     f"{n} ticks at {sc.control_rate_hz} Hz, seed {sc.seed}")
        for k in range(n):
            t = float(t_grid[k])
            plant.begin_tick(head.position[k], head.linear_velocity[k])
            plant.set_reference(ref.position[k], ref.quat[k])
            q, qd = sensor.read(t, plant.q, plant.qd)
            obstacles[0, :3] = head.position[k]
            obstacles[0, 3:6] = head.linear_velocity[k]
            try:
                tau = controller.step(t, q, qd, ref.position[k], ref.quat[k], ref.linear_velocity[k],
                                      ref.angular_velocity[k], obstacles)
            except (ValueError, RuntimeError) as e:
                raise EpisodeError(f"t = {t:.3f} s: controller failed: {e}") from None
            if step_trace is not None:
                step_trace.add(t, q, qd, ref.position[k], ref.quat[k], ref.linear_velocity[k],
                               ref.angular_velocity[k], obstacles, tau)
            tel = controller.telemetry()
            truth = plant.truth()
            tip_p, tip_q = plant.tip_pose()
            h = _store(series, k, plant, truth, tip_p, tip_q, tel, a_br, safety_distance)

            if record:
                recorder.record_tick(t, controller, q, qd, obstacles, ref.position[k], ref.quat[k],
                                     k % visual_every == 0)
                recorder.record_truth(t, truth["surface"], truth["centre"], truth["closing"], h,
                                      int(truth["contacts"]), tip_p, tip_q, ref.position[k], ref.quat[k])
            active, infeasible = bool(tel["qp_active"]), bool(tel["infeasible"])
            if active != prev_active:
                recorder.log(t, "info", "QP constraint active" if active else "QP constraint inactive")
            if infeasible != prev_infeasible:
                recorder.log(t, "warning", "QP infeasible: fallback applied" if infeasible else "QP feasible again")
            prev_active, prev_infeasible = active, infeasible

            if live is not None and k % LIVE_PACE_EVERY == 0:
                ahead = t / live.speed - (time.perf_counter() - wall0)
                if ahead > 0:
                    time.sleep(ahead)  # paced to real time x speed for the live view
            done = k + 1  # tick k is recorded: it counts even if integrating it fails
            plant.step(tau)
            if k % 100 == 99:
                bar.update(100)
    except (PlantError, EpisodeError) as e:
        error = str(e)
    except OSError as e:  # the recording cannot be written (disk full, file too large, I/O error)
        error = f"recording failed: {e}"
    except KeyboardInterrupt as e:
        interrupted, error = e, "interrupted"
    finally:
        bar.close()
    wall = time.perf_counter() - wall0

    t_end = done * sc.dt
    series = {k: v[:done] for k, v in series.items()}
    metrics: dict[str, Any] = {"scenario": sc.name, "variant": variant, "seed": sc.seed,
                               "scenario_file": str(sc.path)}
    if done > 0:
        metrics.update(compute_metrics(series, a_br=a_br, safety_distance=safety_distance,
                                       q_mid=np.asarray(model.q_mid), dt=sc.dt,
                                       tank_delta=tank_delta, qd_max=np.asarray(model.qd_max)))
    else:
        metrics.update({"duration_s": 0.0, "steps": 0})
    metrics["wall_s"] = wall
    metrics["steps_per_wall_s"] = done / wall if wall > 0 else None
    metrics["links"] = links
    if error is not None:
        metrics["error"] = error
    # A signal from here on must not leave half-written files: the remaining steps take milliseconds.
    with signals_deferred():
        try:
            if error is not None:
                recorder.log(t_end, "error", f"episode failed: {error}")
            recorder.log(t_end, "info", f"episode end after {done} ticks ({wall:.2f} s wall)"
                         + ("" if error is None else " with an error"))
            if record:
                log_metrics(recorder, t_end, metrics)
        except OSError as e:  # after a write error the /log entry may not fit either
            error = error or f"recording failed: {e}"
        try:
            recorder.close()
            if partial_path is not None and mcap_path is not None:
                os.replace(partial_path, mcap_path)
        except OSError as e:
            error = error or f"recording failed when closing it: {e}"
        if error is not None:
            metrics["error"] = error
        if metrics_path is not None:
            try:
                write_json_atomic(metrics_path, metrics)
            except OSError as e:
                error = f"{error + '; ' if error else ''}the metrics file {metrics_path} could not be written: {e}"
    if interrupted is not None:
        raise interrupted
    return EpisodeResult(variant, mcap_path, metrics_path, metrics, series, error)


def attach_inputs(recorder: Any, sc: scn.Scenario) -> None:
    """The URDF and the scenario file as MCAP attachments: the recording is self-contained."""
    recorder.attach(Path(sc.robot.urdf).name, "application/xml", 0.0, Path(sc.robot.urdf).read_bytes())
    recorder.attach(Path(sc.path).name, "application/toml", 0.0, sc.text.encode())


def metrics_message(metrics: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The metrics as a /metrics message and its JSON schema, in the form Foxglove's JSON-Schema reader
    takes: intervals ([start, end] pairs) become {start, end} objects; a null (no value) keeps the
    type its key has when it is set."""
    doc = json_ready(metrics)
    props: dict[str, Any] = {}
    for key, value in list(doc.items()):
        if key.endswith("_intervals"):
            doc[key] = [{"start": a, "end": b} for a, b in value or []]
            props[key] = {"type": "array", "items": {"type": "object", "properties": {
                "start": {"type": "number"}, "end": {"type": "number"}}}}
        elif isinstance(value, list):
            item = "string" if value and all(isinstance(v, str) for v in value) else "number"
            props[key] = {"type": "array", "items": {"type": item}}
        elif isinstance(value, bool):
            props[key] = {"type": "boolean"}
        elif isinstance(value, str):
            props[key] = {"type": "string"}
        else:  # numbers, and null for a number that has no value (e.g. ttc_s with no approach)
            props[key] = {"type": "number"}
    schema = {"title": "nscbf.Metrics", "type": "object", "properties": props,
              "description": "The episode's metrics on MuJoCo's true state, as in <stem>.metrics.json (without "
                             "main_task_deviation_*, which needs the other variants' runs)."}
    return doc, schema


def log_metrics(recorder: Any, t: float, metrics: dict[str, Any]) -> None:
    """The final /metrics message."""
    doc, schema = metrics_message(metrics)
    recorder.register_json_channel(METRICS_TOPIC, "nscbf.Metrics", json.dumps(schema))
    recorder.log_json(METRICS_TOPIC, t, json.dumps(doc, allow_nan=False))


class _NoRecording:
    """Stands in for the Recorder when an episode records nothing (record=False)."""

    def log(self, t: float, level: str, message: str) -> None:
        pass

    def attach(self, name: str, media_type: str, t: float, data: bytes) -> None:
        pass

    def log_static_scene(self, t: float, models: list[Any], boxes: list[Any]) -> None:
        pass

    def close(self) -> None:
        pass


def write_json_atomic(path: Path, value: Any) -> None:
    """Writes JSON to a temporary file beside `path`, then renames it over `path`."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes it 0600; the result is an ordinary file
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(json_ready(value), f, indent=2, allow_nan=False)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ---- per-tick storage ------------------------------------------------------------------------

def _allocate(n: int, links: int) -> dict[str, np.ndarray]:
    return {
        "t": np.zeros(n), "q": np.zeros((n, 7)), "qd": np.zeros((n, 7)), "tau": np.zeros((n, 7)),
        "tip_position": np.zeros((n, 3)), "tip_quat": np.zeros((n, 4)),
        "ref_position": np.zeros((n, 3)), "ref_quat": np.zeros((n, 4)),
        "head_position": np.zeros((n, 3)),
        "surface": np.zeros((n, links)), "centre": np.zeros((n, links)), "closing": np.zeros((n, links)),
        "h": np.zeros((n, links)), "contacts": np.zeros(n, dtype=int),
        "ctrl_h_min": np.zeros(n), "qp_active": np.zeros(n, dtype=bool),
        "qp_infeasible": np.zeros(n, dtype=bool), "tank": np.zeros(n),
        "torque_saturated": np.zeros(n, dtype=bool), "rate_limited": np.zeros(n, dtype=bool),
        "k_n": np.zeros(n), "d_n": np.zeros(n), "dk_n": np.zeros(n), "dd_n": np.zeros(n),
        "q_d": np.zeros((n, 7)),
    }


def _store(s: dict[str, np.ndarray], k: int, plant: Plant, truth: dict[str, Any], tip_p: np.ndarray,
           tip_q: np.ndarray, tel: dict[str, Any], a_br: float, safety_distance: np.ndarray) -> np.ndarray:
    s["q"][k] = plant.q
    s["qd"][k] = plant.qd
    s["tau"][k] = tel["tau"]
    s["tip_position"][k] = tip_p
    s["tip_quat"][k] = tip_q
    s["head_position"][k] = plant.head_position()
    s["surface"][k] = truth["surface"]
    s["centre"][k] = truth["centre"]
    s["closing"][k] = truth["closing"]
    h = barrier(truth["centre"], safety_distance, truth["closing"], a_br)
    s["h"][k] = h
    s["contacts"][k] = truth["contacts"]
    s["ctrl_h_min"][k] = tel["h_min"]
    s["qp_active"][k] = tel["qp_active"]
    s["qp_infeasible"][k] = tel["infeasible"]
    s["tank"][k] = tel["tank"]
    s["torque_saturated"][k] = tel["torque_saturated"]
    s["rate_limited"][k] = tel["rate_limited"]
    for key in ("k_n", "d_n", "dk_n", "dd_n", "q_d"):
        s[key][k] = tel[key]
    return h


def controller_settings(controller: Any) -> dict[str, Any]:
    """The controller's effective settings (every default filled in), as the native side reports them."""
    return dict(controller.settings())
