"""Runs episodes: scenario -> native controller + MuJoCo plant in the loop -> MCAP recording + metrics.

Before the first tick: the people's true motion (nscbf.people) and the tracker's estimate of it
(nscbf.sensing) are precomputed for every tick, and so are the controller's obstacle rows (a sphere or
capsule per estimated part).

Per tick k (t = k dt), with one call into Rust (nscbf.EpisodeStepper; MuJoCo's arrays are read and
written in place):
  1. `plant.step1()`: mj_step1 at the parts' poses of tick k (the stepper moved their mocaps)
  2. the stepper: q, qd from MuJoCo (plus the [sensor] table's encoder noise); tau = controller step(t,
     q, qd, task reference, obstacles from the estimate); ground truth from MuJoCo's geom poses, body
     velocities and contacts at the same state (distances, closing speeds, contacts, true tip pose); the
     series for the metrics; the recording: /joint_states, /controller, /safety, /truth (per link, for
     the part with the smallest h there) every tick, /tf and /scene every 10 ms, /log on QP activation,
     deactivation, infeasibility, the tank's blocking and the speed reflex; the torque checked and
     written into ctrl; the parts' mocaps moved to tick k + 1
  3. /people (every part's truth beside its estimate) every 10 ms, from Python
  4. `plant.integrate()`: mj_step2 integrates to t + dt (PlantError on any MuJoCo warning)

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
from nscbf.metrics import SERIES_CHUNK, EpisodeMetrics, MainTaskDeviation, json_ready
from nscbf.recording import PARTIAL_SUFFIX
from nscbf.signals import signals_deferred
from nscbf.people import PartMotion, controller_obstacles, part_motion
from nscbf.plant import BoxGeom, Mismatch, PartGeom, Plant
from nscbf.sensing import JointNoise, Tracker
from nscbf.severity import ContactEvents, contact_summary
from nscbf.trajectory import Trajectory, quat_from_matrix, quat_from_rpy

#: `--variant all` runs no_qp first so that the others' main-task deviation can be computed against it.
ALL_ORDER = ("no_qp", "ns_qp", "no_ns")
VISUAL_RATE_HZ = 100
#: With --live, the loop waits for the wall clock every this many ticks (10 ms at 1 kHz).
LIVE_PACE_EVERY = 10
#: every body part's truth beside the controller's estimate, at VISUAL_RATE_HZ
PEOPLE_TOPIC = "/people"

_VEC3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
PEOPLE_SCHEMA = {
    "title": "nscbf people",
    "description": "Every body part at the tick: its true segment (a = b for a sphere) beside the estimate "
    "the controller got from the sensor, in the order of the metadata truth.parts.",
    "type": "object",
    "properties": {
        "t": {"type": "number"},
        "parts": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string", "description": "person/part"},
            "true_a": _VEC3, "true_b": _VEC3, "estimate_a": _VEC3, "estimate_b": _VEC3,
            "estimate_error_m": {"type": "number", "description": "max over both ends of |estimate - truth| (m)"},
            "estimate_age_s": {"type": "number", "description": "time since the capture the estimate comes from (s)"},
            "h_min": {"type": "number", "description": "truth barrier, min over links, of this part"},
        }}},
    },
    "required": ["t", "parts"],
}

@dataclass
class EpisodeResult:
    """One episode: where it was written, its metrics and the per-tick series they came from (empty unless
    kept: run_episode's keep_series)."""

    variant: str
    mcap_path: Path | None  # None when the episode ran with record=False
    metrics_path: Path | None
    metrics: dict[str, Any]
    series: dict[str, np.ndarray] = field(repr=False)
    error: str | None = None
    #: main_task_deviation_* against the episode's deviation_from (run_variants: no_qp), if given
    deviation: dict[str, Any] | None = None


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
        progress: bool = True, live: Live | None = None, keep_series: bool = True) -> list[EpisodeResult]:
    """Runs one variant or all three; file names as documented in the CLI help. keep_series: as
    run_episode's (the CLI does not keep them)."""
    prep = prepare(scenario_path, variant, out_dir)
    prep.out_dir.mkdir(parents=True, exist_ok=True)
    name = prep.scenario.name
    return run_variants(prep.scenario, prep.variants, prep.out_dir, progress=progress,
                        stem=(lambda v: name) if variant != "all" else (lambda v: f"{name}-{v}"), live=live,
                        keep_series=keep_series)


def run_variants(sc: scn.Scenario, variants: Sequence[str], out_dir: str | Path | None, *, progress: bool = True,
                 stem: Callable[[str], str] | None = None, record: bool = True,
                 live: Live | None = None, keep_series: bool = False) -> list[EpisodeResult]:
    """Runs several variants of one scenario, no_qp first when it is among them, and gives each of the
    others its main_task_deviation_m/_rad against no_qp (0 for no_qp itself), from the episodes' tip
    paths. Results come back in the order run (ALL_ORDER)."""
    ordered = [v for v in ALL_ORDER if v in variants]
    with_baseline = "no_qp" in ordered and len(ordered) > 1
    results: list[EpisodeResult] = []
    with tempfile.TemporaryFile() as f:
        path = TipPathFile(f) if with_baseline else None  # no_qp's, written as it runs
        baseline_ok = False
        for v in ordered:
            res = run_episode(sc, v, out_dir, progress=progress, stem=stem(v) if stem else None, record=record,
                              live=live, keep_series=keep_series, tip_path_out=path if v == "no_qp" else None,
                              deviation_from=path if v == "no_qp" or baseline_ok else None)
            if with_baseline and res.error is None:
                baseline_ok = baseline_ok or v == "no_qp"
                if res.deviation is not None:
                    res.metrics.update(res.deviation)
                    if res.metrics_path is not None:
                        write_json_atomic(res.metrics_path, res.metrics)
            results.append(res)
    return results


class TipPathFile:
    """An episode's tip path on disk (t, tip_position, tip_quat, contacts, manipulability, speed_guarded:
    11 floats per tick), written chunk by chunk by no_qp's run and read back, the same ticks, by each
    variant compared with it: the main-task deviation and its cause without holding either episode in
    memory."""

    COLUMNS = 11

    def __init__(self, f: Any) -> None:
        self.f = f  # a binary file open for reading and writing (a TemporaryFile)

    def write(self, chunk: dict[str, np.ndarray]) -> None:
        block = np.column_stack([chunk["t"], chunk["tip_position"], chunk["tip_quat"], chunk["contacts"],
                                 chunk["manipulability"], chunk["speed_guarded"]])
        self.f.seek(0, os.SEEK_END)
        self.f.write(block.astype("<f8").tobytes())

    def read(self, start: int, n: int) -> dict[str, np.ndarray]:
        self.f.seek(start * self.COLUMNS * 8)
        data = np.fromfile(self.f, dtype="<f8", count=n * self.COLUMNS).reshape(-1, self.COLUMNS)
        return {"t": data[:, 0], "tip_position": data[:, 1:4], "tip_quat": data[:, 4:8], "contacts": data[:, 8],
                "manipulability": data[:, 9], "speed_guarded": data[:, 10]}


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
    """The legacy [head]'s centre (people[0]'s root)."""
    w = sc.people[0].root
    return Trajectory(np.array([x.t for x in w]), np.array([x.position for x in w]))


def make_plant(sc: scn.Scenario, model: Any) -> Plant:
    """The MuJoCo plant of a scenario; truth is reported in the order of the model's capsules and of
    sc.parts. What MuJoCo refuses is a ScenarioError naming the scenario file and the URDF."""
    links = [c["link"] for c in model.capsules()]
    boxes = [BoxGeom(b.name, b.position, b.size, b.rgba, b.attach) for b in sc.boxes]
    parts = [PartGeom(name, part.contact_radius, part.length if part.shape == "capsule" else 0.0)
             for name, (_, part) in zip(sc.part_names, sc.parts)]
    pm = sc.plant
    mismatch = Mismatch(pm.payload_mass_kg, pm.payload_com, pm.link_mass_scale, pm.joint_friction_nm, pm.armature)
    try:
        return Plant(sc.robot.urdf, parts, tip=sc.robot.tip, link_order=links, boxes=boxes, timestep=sc.dt,
                     mismatch=mismatch)
    except PlantError as e:
        raise ScenarioError(f"{sc.path}: robot.urdf: {e}") from None


#: Memory the per-tick series of one episode may take when they are kept (run_episode's keep_series, the
#: API's default; the CLI and campaigns keep none): a longer episode is then refused up front rather than
#: dying of a MemoryError mid-run.
SERIES_MEMORY_LIMIT_BYTES = 4 << 30


def check_series_memory(sc: scn.Scenario, links: int) -> None:
    """ScenarioError naming scenario.duration when keeping the series of `sc` would take more than
    SERIES_MEMORY_LIMIT_BYTES."""
    per_tick = series_bytes_per_tick(len(sc.parts), links)
    if sc.steps * per_tick > SERIES_MEMORY_LIMIT_BYTES:
        limit = SERIES_MEMORY_LIMIT_BYTES // per_tick
        raise ScenarioError(
            f"{sc.path}: scenario.duration: {sc.duration} s at scenario.control_rate_hz = {sc.control_rate_hz} is "
            f"{sc.steps} ticks; keeping its series (keep_series=True) takes {per_tick} bytes per tick, so at most "
            f"{limit} ticks ({limit / sc.control_rate_hz:.0f} s at this rate) fit the "
            f"{SERIES_MEMORY_LIMIT_BYTES >> 30} GiB an episode may use; the CLI keeps none")


def series_bytes_per_tick(parts: int, links: int) -> int:
    """What one tick costs in memory when the series are kept: the series (_allocate) and, while they are
    joined at the end, their chunks (the inputs are computed run by run and do not count)."""
    return 2 * sum(a.nbytes for a in _allocate(1, parts, links).values())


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
    max_obstacles = int(controller_settings(controller)["max_obstacles"])
    if len(sc.parts) > max_obstacles:
        raise ScenarioError(f"{sc.path}: controller.max_obstacles: the people have {len(sc.parts)} body parts, "
                            f"one obstacle each, more than {max_obstacles}")
    return model, controller, make_plant(sc, model)


@dataclass(frozen=True)
class TickInputs:
    """The scripted inputs of the ticks k0, k0 + 1, ...: time, task reference, the parts' true motion, the
    tracker's estimate and its age (per part), the controller's obstacle rows (a sphere or capsule per
    estimated part) and the encoders' noise (None: exact; only for the run's own ticks, not the extra one)."""

    k0: int
    t: np.ndarray
    ref: Any  # nscbf.trajectory.Reference
    truth: PartMotion
    estimate: PartMotion
    age: np.ndarray
    obstacles: np.ndarray
    noise: tuple[np.ndarray, np.ndarray] | None


class EpisodeInputs:
    """An episode's scripted inputs, computed run by run of ticks so that memory does not grow with the
    episode (the tracker's captures are drawn up front: Tracker). Checks the people's motion over the
    whole episode when built (a ScenarioError before anything is written)."""

    def __init__(self, sc: scn.Scenario, model: Any) -> None:
        self.sc, self.task = sc, task_trajectory(sc, model)
        n = sc.steps
        for k0 in range(0, n, SERIES_CHUNK):  # the key frames must not fold a capsule at any tick
            part_motion(sc, np.arange(k0, min(n, k0 + SERIES_CHUNK)) * sc.dt)
        self.tracker = Tracker(sc.sensor, lambda k: part_motion(sc, k * sc.dt), n, len(sc.parts), sc.part_names,
                               sc.dt, sc.seed)
        self.noise = JointNoise(sc.sensor, n, sc.seed)

    def run(self, k0: int, k1: int) -> TickInputs:
        """Ticks k0..k1 - 1 and, for the next tick's mocaps, tick k1 if the episode has it; the noise
        is drawn for k0..k1 - 1 (call with consecutive runs)."""
        ticks = np.arange(k0, min(k1 + 1, self.sc.steps))
        t = ticks * self.sc.dt
        truth = part_motion(self.sc, t)
        estimate, age = self.tracker.estimate(ticks, truth)
        rows = controller_obstacles(self.sc.parts, estimate.a, estimate.b, estimate.va, estimate.vb)
        return TickInputs(k0, t, self.task.sample(t), truth, estimate, age, rows, self.noise.draw(k1 - k0))


def metadata(sc: scn.Scenario, variant: str, links: list[str], controller: Any, model: Any,
             safety_distance: np.ndarray) -> dict[str, dict[str, str]]:
    """MCAP metadata: the scenario (full text), versions, and every parameter the metrics need, so that a
    recording alone reproduces its metrics file."""
    settings = controller_settings(controller)
    return {
        "controller": {"settings": json.dumps(settings)},
        "metrics": {"a_br": repr(float(settings["safety"]["a_br"])),
                    # (L,) with one body part, as before people; (P, L) with several
                    "safety_distance": json.dumps((safety_distance[0] if len(safety_distance) == 1
                                                   else safety_distance).tolist()),
                    "q_mid": json.dumps(np.asarray(model.q_mid).tolist()), "dt": repr(sc.dt),
                    "tank_delta": repr(float(settings["safety"]["tank"]["delta"])),
                    "qd_max": json.dumps(np.asarray(model.qd_max).tolist()),
                    "q_min": json.dumps(np.asarray(model.q_min).tolist()),
                    "q_max": json.dumps(np.asarray(model.q_max).tolist())},
        "scenario": {"file": str(sc.path), "name": sc.name, "seed": str(sc.seed), "toml": sc.text,
                     "duration_s": repr(sc.duration), "control_rate_hz": str(sc.control_rate_hz)},
        "run": {"variant": variant, "nscbf": nscbf.__version__, "mujoco": mujoco.__version__,
                "numpy": np.__version__, "python": platform.python_version()},
        "truth": {"links": json.dumps(links), "parts": json.dumps(sc.part_names),
                  "regions": json.dumps([part.region for _, part in sc.parts])},
    }




def run_episode(sc: scn.Scenario, variant: str, out_dir: str | Path | None, progress: bool = True,
                stem: str | None = None, record: bool = True, step_trace: Any = None,
                live: Live | None = None, keep_series: bool = True, tip_path_out: TipPathFile | None = None,
                deviation_from: TipPathFile | None = None) -> EpisodeResult:
    """One closed-loop episode. Writes OUT/<stem>.mcap and OUT/<stem>.metrics.json. A failure during the
    episode is logged in the recording, stored in the result's `error` and in the metrics file
    (`error` key); it does not raise. With record=False it writes nothing (out_dir is unused) and only
    returns the metrics and series: campaigns run thousands of episodes this way. `step_trace`
    (nscbf.trace.StepTrace) collects every controller call for the Rust tick timer. The metrics are
    computed online from chunks of SERIES_CHUNK ticks, and keep_series=False keeps no series, so that
    memory does not grow with the episode's length. tip_path_out: the tip path is written there;
    deviation_from: the main-task deviation against the tip path there (result.deviation)."""
    stem = stem or sc.name
    model, controller, plant = episode_parts(sc, variant)
    if keep_series:
        check_series_memory(sc, len(model.capsules()))
    links, parts = plant.link_names, sc.part_names
    settings = controller_settings(controller)
    a_br = float(settings["safety"]["a_br"])
    tank_delta = float(settings["safety"]["tank"]["delta"])
    r_links = np.array([c["radius"] for c in model.capsules()])
    # D_s per (part, link): the part's protective radius and the link's (the truth barrier's)
    safety_distance = np.array([part.radius for _, part in sc.parts])[:, None] + r_links[None, :]

    n = sc.steps
    inputs = EpisodeInputs(sc, model)
    cur = inputs.run(0, min(n, SERIES_CHUNK))
    estimate_error_max = estimate_age_max = 0.0
    stepper: Any = None
    online = EpisodeMetrics(a_br=a_br, safety_distance=safety_distance, q_mid=np.asarray(model.q_mid), dt=sc.dt,
                            tank_delta=tank_delta, qd_max=np.asarray(model.qd_max), parts=parts, links=links,
                            q_min=np.asarray(model.q_min), q_max=np.asarray(model.q_max))
    contacts = ContactEvents(parts, [part.region for _, part in sc.parts], links, sc.dt,
                             robot_mass_kg=plant.moving_mass(), payload_kg=sc.plant.payload_mass_kg)
    kept: list[dict[str, np.ndarray]] = []
    deviation = MainTaskDeviation() if deviation_from is not None else None
    fed = 0  # ticks fed to the metrics so far

    def consume(chunk: dict[str, np.ndarray]) -> None:
        """Feeds the stepper's series of ticks fed..fed+len (those of the current input run, < done) to
        the online metrics."""
        nonlocal fed, estimate_error_max, estimate_age_max
        m = min(len(chunk["q"]), done - fed)
        if m <= 0:
            return
        rows = slice(fed - cur.k0, fed - cur.k0 + m)
        chunk = {"t": cur.t[rows], "ref_position": cur.ref.position[rows], "ref_quat": cur.ref.quat[rows],
                 **{key: v[:m] for key, v in chunk.items()}}
        est, tru = cur.estimate, cur.truth
        err = np.maximum(np.linalg.norm(est.a[rows] - tru.a[rows], axis=-1),
                         np.linalg.norm(est.b[rows] - tru.b[rows], axis=-1))
        estimate_error_max = max(estimate_error_max, float(err.max()))
        estimate_age_max = max(estimate_age_max, float(cur.age[rows].max()))
        online.add(chunk)
        contacts.add(chunk)
        if tip_path_out is not None:
            tip_path_out.write(chunk)
        if deviation is not None and deviation_from is not None:
            deviation.add(chunk, deviation_from.read(fed, m))
        if keep_series:
            kept.append(chunk)
        fed += m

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
    visual_every = max(1, round(sc.control_rate_hz / VISUAL_RATE_HZ))
    error: str | None = None
    interrupted: KeyboardInterrupt | None = None
    done = 0
    qd_max = np.asarray(model.qd_max, dtype=float)
    stop_on_reflex = sc.plant.reflex == "stop"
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
            recorder.register_json_channel(PEOPLE_TOPIC, "nscbf.People", json.dumps(PEOPLE_SCHEMA))
        q0 = np.asarray(sc.robot.q0, dtype=float)
        tm = cur.truth
        plant.reset(q0, tm.a[0], tm.va[0], tm.b[0], tm.vb[0])
        controller.reset(q0)
        recorder.log(0.0, "info", f"episode start: scenario {sc.name} ({sc.path}), variant {variant}, "
                     f"{n} ticks at {sc.control_rate_hz} Hz, seed {sc.seed}")
        stepper = nscbf.EpisodeStepper(
            controller, recorder if record else None, plant.data, ticks=n, dt=sc.dt, qd_max=qd_max.tolist(),
            stop_on_reflex=stop_on_reflex, part_names=parts, visual_every=visual_every,
            safety_distance=safety_distance.ravel().tolist(), a_br=a_br, **plant.stepper_layout())
        stepper.set_inputs(**_stepper_inputs(cur))
        _raise_for(stepper.place_tick(0))
        for k in range(n):
            if k > cur.k0 and k % SERIES_CHUNK == 0:  # the next run of inputs (its first tick placed already)
                cur = inputs.run(k, min(n, k + SERIES_CHUNK))
                stepper.set_inputs(**_stepper_inputs(cur))
            i = k - cur.k0
            plant.step1()
            outcome = stepper.tick(k)  # the whole tick in Rust; see nscbf.plant's tick protocol
            if outcome is not None and outcome[0] == "controller":
                raise EpisodeError(f"t = {k * sc.dt:.3f} s: controller failed: {outcome[1]}")
            done = k + 1  # tick k is recorded: it counts even if integrating it fails
            if step_trace is not None:
                r = cur.ref
                step_trace.add(k * sc.dt, *stepper.last_step()[:2], r.position[i], r.quat[i], r.linear_velocity[i],
                               r.angular_velocity[i], cur.obstacles[i], stepper.last_step()[2], r.linear_acceleration[i],
                               r.angular_acceleration[i])
            if record and k % visual_every == 0:
                recorder.log_json(PEOPLE_TOPIC, k * sc.dt, json.dumps(
                    _people_message(k * sc.dt, parts, cur.truth, cur.estimate, cur.age, i, stepper.part_h_min())))
            _raise_for(outcome)
            if live is not None and k % LIVE_PACE_EVERY == 0:
                ahead = k * sc.dt / live.speed - (time.perf_counter() - wall0)
                if ahead > 0:
                    time.sleep(ahead)  # paced to real time x speed for the live view
            plant.integrate()
            if k % 100 == 99:
                bar.update(100)
            if done % SERIES_CHUNK == 0:
                consume(stepper.take_series(SERIES_CHUNK))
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
    if stepper is not None:
        consume(stepper.take_series())  # the rest, and only ticks that count (done)
    metrics: dict[str, Any] = {"scenario": sc.name, "variant": variant, "seed": sc.seed,
                               "scenario_file": str(sc.path)}
    if done > 0:
        metrics.update(online.result())
        metrics["contact_list"] = contacts.result()
        metrics.update(contact_summary(metrics["contact_list"]))
        metrics["estimate_error_max_m"] = estimate_error_max
        metrics["estimate_age_max_s"] = estimate_age_max
    else:
        metrics.update({"duration_s": 0.0, "steps": 0})
    metrics["wall_s"] = wall
    metrics["steps_per_wall_s"] = done / wall if wall > 0 else None
    metrics["links"] = links
    metrics["parts"] = parts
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
    series = {key: np.concatenate([c[key] for c in kept]) for key in kept[0]} if kept else {}
    return EpisodeResult(variant, mcap_path, metrics_path, metrics, series, error,
                         deviation=deviation.result() if deviation is not None and fed > 0 else None)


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

def _allocate(n: int, parts: int, links: int) -> dict[str, np.ndarray]:
    """The per-tick series of an episode, as the native EpisodeStepper returns them (its `series()`) with
    the runner's t, ref_position and ref_quat: what one tick costs in memory."""
    pl = (n, parts, links)
    return {
        "t": np.zeros(n), "q": np.zeros((n, 7)), "qd": np.zeros((n, 7)), "tau": np.zeros((n, 7)),
        "tip_position": np.zeros((n, 3)), "tip_quat": np.zeros((n, 4)),
        "ref_position": np.zeros((n, 3)), "ref_quat": np.zeros((n, 4)),
        "part_position": np.zeros((n, parts, 3)),
        "surface": np.zeros(pl), "centre": np.zeros(pl), "closing": np.zeros(pl), "rel_speed": np.zeros(pl),
        "h": np.zeros(pl), "contact_pairs": np.zeros(pl, dtype=np.int16), "contacts": np.zeros(n, dtype=int),
        "ctrl_h_min": np.zeros(n), "qp_active": np.zeros(n, dtype=bool),
        "qp_infeasible": np.zeros(n, dtype=bool), "tank": np.zeros(n),
        "torque_saturated": np.zeros(n, dtype=bool), "rate_limited": np.zeros(n, dtype=bool),
        "speed_guarded": np.zeros(n, dtype=bool),
        "k_n": np.zeros(n), "d_n": np.zeros(n), "dk_n": np.zeros(n), "dd_n": np.zeros(n),
        "q_d": np.zeros((n, 7)), "demanding": np.zeros(n, dtype=bool), "fallback_ticks": np.zeros(n, dtype=int),
        "manipulability": np.zeros(n),
    }


def _stepper_inputs(run: TickInputs) -> dict[str, Any]:
    """A run of inputs as the EpisodeStepper's keywords (its rows are ticks run.k0, run.k0 + 1, ...)."""
    r, tm = run.ref, run.truth
    return {"k0": run.k0, "ref_position": r.position, "ref_quat": r.quat, "ref_linear_velocity": r.linear_velocity,
            "ref_angular_velocity": r.angular_velocity, "ref_linear_acceleration": r.linear_acceleration,
            "ref_angular_acceleration": r.angular_acceleration, "part_a": tm.a, "part_b": tm.b, "part_va": tm.va,
            "part_vb": tm.vb, "obstacles": run.obstacles, "encoder_noise": run.noise}


def _raise_for(outcome: tuple[str, str] | None) -> None:
    """The native stepper's verdict on a tick as the loop's exceptions: a refused torque or a part state
    MuJoCo must not get is the plant's error, the reflex's stop the episode's."""
    if outcome is None:
        return
    kind, message = outcome
    if kind in ("torque", "plant"):
        raise PlantError(message)
    raise EpisodeError(message)


def _people_message(t: float, parts: list[str], truth: PartMotion, est: PartMotion, age: np.ndarray, k: int,
                    h_min: list[float]) -> dict[str, Any]:
    """/people: per part, the true and the estimated segment ends, the estimate's error and age, and the
    part's truth h_min over the links."""
    err = np.maximum(np.linalg.norm(est.a[k] - truth.a[k], axis=1), np.linalg.norm(est.b[k] - truth.b[k], axis=1))
    return {"t": t, "parts": [
        {"name": name, "true_a": truth.a[k, j].tolist(), "true_b": truth.b[k, j].tolist(),
         "estimate_a": est.a[k, j].tolist(), "estimate_b": est.b[k, j].tolist(),
         "estimate_error_m": float(err[j]), "estimate_age_s": float(age[k, j]), "h_min": h_min[j]}
        for j, name in enumerate(parts)]}


def controller_settings(controller: Any) -> dict[str, Any]:
    """The controller's effective settings (every default filled in), as the native side reports them."""
    return dict(controller.settings())
