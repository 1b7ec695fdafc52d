"""Family files: a base scenario plus distributions and domain generators; episode i of a family is an
ordinary scenario dict, validated by nscbf.scenario like any scenario file (docs/campaigns.md).

Every random number of episode i is a uniform u in [0, 1) drawn from np.random.default_rng([seed, i,
stage]) in a fixed order (never global state) and mapped through a distribution's inverse CDF, so that episode
i depends only on (family file, its seed, i). The same mapping lets the search (nscbf.campaign.search)
set the continuous u's itself: a `Draws` source takes a vector of u's by name and keeps the discrete
draws of a reference episode.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import math
import os
import re
import statistics
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import tomli_w

from nscbf import scenario as scn
from nscbf.errors import ScenarioError
from nscbf.trajectory import quat_from_rpy

DISTRIBUTIONS = ("uniform", "normal", "log_uniform", "choice", "integer")
SIDES = {  # approach directions (azimuth, elevation) in rad, world frame: the robot faces +x
    "front": (0.0, 0.0), "back": (math.pi, 0.0), "left": (math.pi / 2, 0.0), "right": (-math.pi / 2, 0.0),
    "above": (0.0, math.pi / 2),
}
_PATH_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")
_U_EDGE = 1e-12  # keeps inverse CDFs finite


# ---- distributions -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Dist:
    """A distribution, or a constant (kind "const"), mapped from u in [0, 1) by its inverse CDF."""

    kind: str
    args: tuple[Any, ...]
    lo: float | None = None  # normal only: truncation
    hi: float | None = None

    @property
    def continuous(self) -> bool:
        return self.kind in ("uniform", "normal", "log_uniform")

    def value(self, u: float) -> Any:
        u = min(max(u, 0.0), 1.0 - _U_EDGE)
        a = self.args
        if self.kind == "const":
            return a[0]
        if self.kind == "uniform":
            return a[0] + u * (a[1] - a[0])
        if self.kind == "log_uniform":
            return math.exp(math.log(a[0]) + u * (math.log(a[1]) - math.log(a[0])))
        if self.kind == "normal":
            nd = statistics.NormalDist(a[0], a[1])
            c_lo = nd.cdf(self.lo) if self.lo is not None else 0.0
            c_hi = nd.cdf(self.hi) if self.hi is not None else 1.0
            c = min(max(c_lo + u * (c_hi - c_lo), _U_EDGE), 1.0 - _U_EDGE)
            return min(max(nd.inv_cdf(c), self.lo if self.lo is not None else -math.inf),
                       self.hi if self.hi is not None else math.inf)
        if self.kind == "choice":
            return copy.deepcopy(a[int(u * len(a))])
        if self.kind == "integer":
            return int(a[0] + int(u * (a[1] - a[0] + 1)))
        raise AssertionError(self.kind)

    def upper(self) -> Any:
        """The largest value (for sizing: how many slots to draw)."""
        return self.value(1.0) if self.kind != "choice" else max(self.args)


def parse_dist(value: Any, key: str, err: Callable[[str, str], ScenarioError], *, allow_const: bool = True) -> Dist:
    """{uniform = [lo, hi]} | {normal = [mean, std], min?, max?} | {log_uniform = [lo, hi]} |
    {choice = [a, b, ...]} | {integer = [lo, hi]} (inclusive) | a plain value (constant)."""
    if not isinstance(value, dict):
        if not allow_const:
            raise err(key, f"must be a distribution table ({', '.join(DISTRIBUTIONS)}), got {scn._type(value)}")
        _finite(value, key, err)
        return Dist("const", (value,))
    kinds = [k for k in value if k in DISTRIBUTIONS]
    extra = sorted(set(value) - set(DISTRIBUTIONS) - ({"min", "max"} if "normal" in value else set()))
    if len(kinds) != 1 or extra:
        raise err(key, f"must have exactly one of {', '.join(DISTRIBUTIONS)}"
                  + (f" (unknown key {extra[0]!r})" if extra else ""))
    kind = kinds[0]
    args = value[kind]
    k = f"{key}.{kind}"
    if not isinstance(args, list) or not args:
        raise err(k, f"must be a non-empty array, got {scn._type(args)}")
    if kind == "choice":
        _finite(args, k, err)
        return Dist(kind, tuple(args))
    if len(args) != 2:
        raise err(k, f"must be an array of 2 numbers, got an array of {len(args)}")
    if kind == "integer":
        if not all(isinstance(x, int) and not isinstance(x, bool) for x in args) or args[0] > args[1]:
            raise err(k, f"must be [lo, hi], integers with lo <= hi, got {args}")
        return Dist(kind, tuple(args))
    nums = [_number(x, f"{k}[{i}]", err) for i, x in enumerate(args)]
    if kind == "uniform" and not nums[0] <= nums[1]:
        raise err(k, f"must be [lo, hi] with lo <= hi, got {args}")
    if kind == "log_uniform" and not 0 < nums[0] <= nums[1]:
        raise err(k, f"must be [lo, hi] with 0 < lo <= hi, got {args}")
    if kind == "normal":
        if not nums[1] > 0:
            raise err(k, f"must be [mean, std] with std > 0, got {args}")
        lo = _number(value["min"], f"{key}.min", err) if "min" in value else None
        hi = _number(value["max"], f"{key}.max", err) if "max" in value else None
        if lo is not None and hi is not None and not lo < hi:
            raise err(f"{key}.max", f"must be > min {lo}, got {hi}")
        return Dist(kind, tuple(nums), lo, hi)
    return Dist(kind, tuple(nums))


class Draws:
    """The source of every u of one episode: one stream per stage (params, start, task, head), each
    np.random.default_rng([seed, i, stage]), drawn in call order, so that a retry in one stage does not
    shift the draws of the next. `fixed` replaces the u of the named continuous draws (the search); a
    retry after a rejection draws under another name (`attempt`), so only the first attempt is steered."""

    STAGES = ("params", "start", "task", "head")

    def __init__(self, seed: int, index: int, fixed: Mapping[str, float] | None = None) -> None:
        self.seed, self.index = seed, index
        self.rng = self.stage("params")
        self.fixed = dict(fixed or {})
        self.attempt = 0
        self.continuous: dict[str, float] = {}  # name -> u of the continuous draws made (first attempt)

    def stage(self, name: str) -> np.random.Generator:
        self.rng = np.random.default_rng([self.seed, self.index, self.STAGES.index(name)])
        return self.rng

    def draw(self, name: str, dist: Dist) -> Any:
        u = float(self.rng.random())  # always consumed: discrete draws stay those of episode i
        if dist.kind == "const":
            return dist.value(0.0)
        key = name if self.attempt == 0 else f"{name}@{self.attempt}"
        if dist.continuous and key in self.fixed:
            u = self.fixed[key]
        if dist.continuous and self.attempt == 0:
            self.continuous[key] = u
        return dist.value(u)


# ---- the family ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class StartGen:
    mode: str  # "uniform" in the joint limits, or "around" one of `centres`
    centres: tuple[tuple[float, ...], ...]
    spread: Dist  # rad, half-width of the uniform perturbation per joint (mode "around")
    margin: float  # rad kept from every joint limit
    table_clearance: float  # m between every moving capsule and the table top z = 0
    min_manipulability: float
    max_tries: int


@dataclass(frozen=True)
class TaskGen:
    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]
    count: Dist
    rpy: tuple[float, float, float] | None
    start: Dist  # s, when the first segment begins
    peak_speed: Dist  # m/s of the minimum-jerk segments
    hold: Dist  # s at each waypoint
    min_segment: float
    max_tries: int


@dataclass(frozen=True)
class HeadGen:
    links: tuple[str, ...]
    sides: tuple[str, ...]
    jitter: float  # rad: azimuth and elevation vary by +-jitter around the side's direction
    count: Dist
    start: Dist  # s, when the first approach begins
    peak_speed: Dist
    travel: Dist  # m from an approach's start point to its lean point
    lean_depth: Dist  # m inside the protective distance D_s at the lean point (negative: stops outside)
    dwell: Dist
    gap: Dist  # s between approaches
    along: Dist  # where along the link's segment (0 .. 1) the approach aims
    transit_speed: float  # m/s between approaches (around the robot)
    retreat_speed: float  # m/s: the least peak speed of a retreat
    park_radius: float  # m from the base axis that transits keep
    leave_by: float  # s before the end by which the head has left
    max_tries: int
    person: str | None = None  # a [[people]] entry whose root the approaches move (None: the [head])
    part: str = "head"  # the part of that person the approaches steer (its rest centre follows the path)


@dataclass(frozen=True)
class Family:
    path: Path
    text: str
    name: str
    description: str
    seed: int
    base: dict[str, Any]  # the [base] scenario table (mutable copies are made per episode)
    params: tuple[tuple[str, Dist], ...]  # dotted path -> distribution
    start: StartGen | None
    task: TaskGen | None
    head: HeadGen | None
    expect: dict[str, dict[str, str]] = field(default_factory=dict)  # variant -> rate name -> condition

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()


def load(path: str | Path) -> Family:
    """Reads and validates a family file; ScenarioError `FILE: KEY: what is wrong` on any problem,
    including a base scenario (or a sampled episode 0) that nscbf.scenario rejects."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ScenarioError(f"{path}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ScenarioError(f"{path}: not UTF-8 text: {e}") from None
    return loads(text, path)


def loads(text: str, path: Path) -> Family:
    def err(key: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{path}: {key}: {msg}" if key else f"{path}: {msg}")

    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise err("", f"not valid TOML: {e}") from None
    _keys(doc, "", {"family", "base"}, {"params", "generate", "expect"}, err)
    fam = _keys(doc["family"], "family", {"name", "seed"}, {"description"}, err)
    name = fam["name"]
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "_-" for c in name):
        raise err("family.name", f"must be non-empty letters, digits, '_' or '-', got {name!r}")
    seed = fam["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise err("family.seed", f"must be an integer in [0, 2^63), got {seed!r}")
    description = fam.get("description", "")
    if not isinstance(description, str):
        raise err("family.description", f"must be a string, got {scn._type(description)}")

    base = doc["base"]
    if not isinstance(base, dict):
        raise err("base", f"must be a table (a scenario), got {scn._type(base)}")
    sc_base = scn.from_dict(_with_identity(copy.deepcopy(base), name, 0), path, text, key_prefix="base.")
    model = _model(str(sc_base.robot.urdf), sc_base.robot.tip)

    gen = doc.get("generate", {})
    _keys(gen, "generate", set(), {"start", "task", "head"}, err)
    start = _start_gen(gen["start"], model, err) if "start" in gen else None
    task = _task_gen(gen["task"], err) if "task" in gen else None
    head = _head_gen(gen["head"], model, err) if "head" in gen else None
    if head is not None:
        _driven_part(sc_base, head, err)  # the person and part exist
    generated = {"robot.q0": start, "task.waypoints": task, "head.waypoints": head}
    if head is not None and head.person is not None:
        del generated["head.waypoints"]
        generated[f"people[{_person_index(base, head.person)}].root"] = head

    params = []
    raw_params = doc.get("params", {})
    if not isinstance(raw_params, dict):
        raise err("params", f"must be a table, got {scn._type(raw_params)}")
    for key, spec in _flatten_params(raw_params):
        pk = f"params.{key}"
        for g, on in generated.items():
            if on is not None and (key == g or key.startswith(g + "[") or key.startswith(g + ".")):
                raise err(pk, f"is generated by [generate.{_GEN_OF.get(g, 'head')}]; set it there or remove the generator")
        if key in ("scenario.name", "scenario.seed"):
            raise err(pk, "is set per episode (<family>-<index>, and a seed derived from the family's)")
        _check_path(base, key, pk, err)
        params.append((key, parse_dist(spec, pk, err, allow_const=True)))

    expect: dict[str, dict[str, str]] = {}
    raw_expect = doc.get("expect", {})
    if not isinstance(raw_expect, dict):
        raise err("expect", f"must be a table, got {scn._type(raw_expect)}")
    from nscbf.campaign.stats import RATE_NAMES
    from nscbf.check import Condition

    for variant, conds in raw_expect.items():
        if variant not in scn.VARIANTS or not isinstance(conds, dict):
            raise err(f"expect.{variant}", f"must be a table named after a variant ({', '.join(scn.VARIANTS)})")
        for rate, cond in conds.items():
            ek = f"expect.{variant}.{rate}"
            if rate not in RATE_NAMES:
                raise err(ek, f"unknown rate (choose from {', '.join(RATE_NAMES)})")
            if not isinstance(cond, str):
                raise err(ek, f"must be a condition string like \"<= 0.05\", got {scn._type(cond)}")
            Condition.parse(cond, f"{path}: {ek}")
        expect[variant] = dict(conds)

    family = Family(path=path, text=text, name=name, description=description, seed=seed, base=base,
                    params=tuple(params), start=start, task=task, head=head, expect=expect)
    # a family whose episodes cannot be valid scenarios fails here, not mid-campaign
    from nscbf.runner import episode_parts

    first = sample(family, 0)
    for v in scn.VARIANTS:
        episode_parts(first.scenario, v)  # the validation every episode passes (controller, plant, ...)
    return family


_GEN_OF = {"robot.q0": "start", "task.waypoints": "task", "head.waypoints": "head"}


# ---- sampling ------------------------------------------------------------------------------------

@dataclass
class Sample:
    """Episode `index` of a family: the scenario (dict, TOML text and validated Scenario), the sampled
    parameters (flat name -> scalar, for the results table) and the generators' rejection counts."""

    index: int
    doc: dict[str, Any]
    scenario: scn.Scenario
    params: dict[str, Any]
    rejections: dict[str, int]
    continuous: dict[str, float]  # name -> u of the continuous draws (what the search can steer)

    def toml(self, urdf_relative_to: Path | None = None) -> str:
        """The scenario as a file that `nscbf run` accepts: robot.urdf absolute, or relative to a folder."""
        doc = copy.deepcopy(self.doc)
        urdf = self.scenario.robot.urdf
        doc["robot"]["urdf"] = os.path.relpath(urdf, urdf_relative_to) if urdf_relative_to else str(urdf)
        head = f"# episode {self.index} of family {self.scenario.name.rsplit('-', 1)[0]}, sampled by nscbf campaign sample\n"
        return head + tomli_w.dumps(doc)


def episode_name(family: Family, index: int) -> str:
    return f"{family.name}-{index:06d}"


def sample(family: Family, index: int, fixed: Mapping[str, float] | None = None) -> Sample:
    """Episode `index`: the base with [params] applied, then the generators (start, task, head).
    ScenarioError when a generator exhausts its tries or the result is not a valid scenario."""
    if index < 0:
        raise ScenarioError(f"--index: must be >= 0, got {index}")
    draws = Draws(family.seed, index, fixed)
    doc = _with_identity(copy.deepcopy(family.base), family.name, index)
    doc["scenario"]["seed"] = int(np.random.SeedSequence([family.seed, index]).generate_state(1, np.uint64)[0] >> 1)
    params: dict[str, Any] = {}
    where = Path(f"{family.path}#episode={index}")
    for key, dist in family.params:
        value = draws.draw(key, dist)
        _set_path(doc, key, value)
        params[key] = value
    rejections: dict[str, int] = {}
    base_sc = scn.from_dict(copy.deepcopy(doc), where, "")
    model = _model(str(base_sc.robot.urdf), base_sc.robot.tip)
    duration = base_sc.duration
    q0 = np.asarray(base_sc.robot.q0, dtype=float)
    if family.start is not None:
        draws.stage("start")
        q0, rejections["start"] = _retry(draws, family.start.max_tries, "start", where,
                                         lambda: _sample_start(family.start, model, draws))
        doc["robot"]["q0"] = [float(x) for x in q0]
        params.update({f"q0[{j}]": float(x) for j, x in enumerate(q0)})
    if family.task is not None:
        draws.stage("task")
        # counts are drawn once, outside the retries, so that rejections do not bias them
        n_task = int(draws.draw("task.count", family.task.count))
        wps, rejections["task"] = _retry(draws, family.task.max_tries, "task", where,
                                         lambda: _sample_task(family.task, model, q0, duration, n_task, draws))
        doc["task"]["waypoints"] = wps
        params["task.waypoints"] = len(wps)
    if family.head is not None:
        person, part = _driven_part(base_sc, family.head)
        draws.stage("head")
        n_head = int(draws.draw("head.count", family.head.count))
        (wps, info), rejections["head"] = _retry(
            draws, family.head.max_tries, "head", where,
            lambda: _sample_head(family.head, model, q0, duration, part.radius, part.contact_radius, n_head, draws))
        if family.head.person is None:
            doc["head"]["waypoints"] = wps
        else:  # the root follows the path less the part's rest offset, so that the part follows it
            c, s = np.cos(person.yaw), np.sin(person.yaw)
            key = part.keys[0]
            rest = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ ((np.array(key.a) + np.array(key.b)) / 2)
            doc["people"][_person_index(doc, person.name)]["root"] = [
                {"t": w["t"], "position": [float(x) for x in np.asarray(w["position"]) - rest]} for w in wps]
        params.update(info)
    text = tomli_w.dumps(doc)
    sc = scn.from_dict(tomllib.loads(text), where, text)
    scn.check_against_model(sc, model)
    return Sample(index, doc, sc, params, rejections, dict(draws.continuous))


def _retry(draws: Draws, tries: int, what: str, where: Path, fn: Callable[[], Any]) -> tuple[Any, int]:
    """fn() until it returns non-None; (result, rejections). Draws after the first attempt are unsteered."""
    attempt0 = draws.attempt
    try:
        for k in range(tries):
            draws.attempt = attempt0 + k
            out = fn()
            if out is not None:
                return out, k
    finally:
        draws.attempt = attempt0
    raise ScenarioError(f"{where}: generate.{what}: no acceptable sample in {tries} tries (max_tries); "
                        f"widen its ranges")


def _sample_start(g: StartGen, model: Any, draws: Draws) -> np.ndarray | None:
    lo = np.asarray(model.q_min) + g.margin
    hi = np.asarray(model.q_max) - g.margin
    if g.mode == "uniform":
        q = np.array([draws.draw(f"start.q[{j}]", Dist("uniform", (lo[j], hi[j]))) for j in range(7)])
    else:
        centre = np.asarray(draws.draw("start.centre", Dist("choice", g.centres)), dtype=float)
        spread = float(draws.draw("start.spread", g.spread))
        q = centre + np.array([draws.draw(f"start.dq[{j}]", Dist("uniform", (-1.0, 1.0))) for j in range(7)]) * spread
        q = np.clip(q, lo, hi)
    if not _posture_ok(model, q, g.table_clearance, g.min_manipulability):
        return None
    return q


def _posture_ok(model: Any, q: np.ndarray, table_clearance: float, min_manipulability: float) -> bool:
    """Every moving capsule above the table, and J(q) far enough from singular for the controller."""
    poses = np.asarray(model.link_poses(q))
    names = list(model.link_names)
    for c in model.capsules():
        T = poses[names.index(c["link"])]
        for p in (c["a"], c["b"]):
            z = (T[:3, :3] @ np.asarray(p) + T[:3, 3])[2]
            if c["link"] != "panda_link1" and z - c["radius"] < table_clearance:
                return False
    J = np.asarray(model.jacobian(q))
    return math.sqrt(max(np.linalg.det(J @ J.T), 0.0)) >= min_manipulability


def _sample_task(g: TaskGen, model: Any, q0: np.ndarray, duration: float, n: int,
                 draws: Draws) -> list[dict] | None:
    n_max = int(g.count.upper())
    t_prev = float(draws.draw("task.start", g.start))
    speed = float(draws.draw("task.peak_speed", g.peak_speed))
    pose0 = np.asarray(model.pose(q0))
    rot = _rpy_matrix(g.rpy) if g.rpy is not None else pose0[:3, :3]
    p_prev, q_prev = pose0[:3, 3], q0
    wps = []
    for j in range(n_max):
        p = np.array([draws.draw(f"task.wp[{j}].{ax}", Dist("uniform", (g.box_min[a], g.box_max[a])))
                      for a, ax in enumerate("xyz")])
        hold = float(draws.draw(f"task.wp[{j}].hold", g.hold))
        if j >= n:
            continue
        seg = max(g.min_segment, 1.875 * float(np.linalg.norm(p - p_prev)) / speed)
        t = t_prev + (hold if j > 0 else 0.0) + seg
        if t > duration:
            return None
        for frac in (0.5, 1.0):  # the segment's middle and its end must be reachable
            pose = np.eye(4)
            pose[:3, :3] = rot
            pose[:3, 3] = p_prev + frac * (p - p_prev)
            q_prev = _reach(model, pose, q_prev)
            if q_prev is None:
                return None
        wp: dict[str, Any] = {"t": round(t, 3), "position": [float(x) for x in p]}
        if j == 0 and g.rpy is not None:
            wp["rpy"] = list(g.rpy)
        wps.append(wp)
        p_prev, t_prev = p, round(t, 3)
    return wps


def _reach(model: Any, pose: np.ndarray, q_init: np.ndarray) -> np.ndarray | None:
    """A joint configuration inside the limits with this tip pose (the controller's own q_D solver), or None."""
    from nscbf._native import solve_q_desired

    try:
        q = np.asarray(solve_q_desired(model, pose, q_init))
    except ValueError:
        return None
    got = np.asarray(model.pose(q))
    if np.linalg.norm(got[:3, 3] - pose[:3, 3]) > 1e-3 or np.linalg.norm(got[:3, :3] - pose[:3, :3]) > 1e-2:
        return None
    if np.any(q < np.asarray(model.q_min)) or np.any(q > np.asarray(model.q_max)):
        return None
    return q


def _sample_head(g: HeadGen, model: Any, q0: np.ndarray, duration: float, r_o: float, r_contact: float,
                 n: int, draws: Draws) -> tuple[list[dict], dict[str, Any]] | None:
    import nscbf

    caps = {c["link"]: c for c in model.capsules()}
    poses = np.asarray(model.link_poses(q0))
    names = list(model.link_names)
    n_max = int(g.count.upper())
    t = float(draws.draw("head.start", g.start))
    slots = []
    for k in range(n_max):
        s = {key: draws.draw(f"head.a[{k}].{key}", dist) for key, dist in (
            ("link", Dist("choice", g.links)), ("side", Dist("choice", g.sides)), ("peak_speed", g.peak_speed),
            ("travel", g.travel), ("lean_depth", g.lean_depth), ("dwell", g.dwell), ("gap", g.gap),
            ("along", g.along), ("d_azimuth", Dist("uniform", (-g.jitter, g.jitter))),
            ("d_elevation", Dist("uniform", (-g.jitter, g.jitter))))}
        slots.append(s)
    info: dict[str, Any] = {"head.approaches": n}
    points: list[tuple[float, np.ndarray]] = []
    for k, s in enumerate(slots[:n]):
        cap = caps[s["link"]]
        T = poses[names.index(s["link"])]
        a, b = (T[:3, :3] @ np.asarray(cap[e]) + T[:3, 3] for e in ("a", "b"))
        target = a + s["along"] * (b - a)
        az0, el0 = SIDES[s["side"]]
        el = min(max(el0 + s["d_elevation"], -math.pi / 2), math.pi / 2)
        az = az0 + s["d_azimuth"]
        direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        axis = (b - a) / max(float(np.linalg.norm(b - a)), 1e-9)
        perpendicular = direction - axis * float(direction @ axis)  # so that the lean point is at lean_dist
        if np.linalg.norm(perpendicular) < 0.2:  # the side is along the link: no clean perpendicular
            return None
        direction = perpendicular / np.linalg.norm(perpendicular)
        lean_dist = cap["radius"] + r_o - s["lean_depth"]
        lean = target + direction * lean_dist
        start = target + direction * (lean_dist + s["travel"])
        for p in (lean, start):
            if p[2] < r_contact + 0.02:  # the head stays above the table top
                return None
        # the approach starts clear of the whole robot (every capsule outside D_s + 5 cm)
        d = np.asarray(nscbf.capsule_distances(model, q0, start[None, :])["d"])[:, 0]
        radii = np.array([c["radius"] for c in model.capsules()])
        if np.any(d < radii + r_o + 0.05):
            return None
        if k == 0:
            points.append((0.0, start))
            if t > 0:
                points.append((t, start))
        else:
            t = _transit(points, start, t, g)
            if s["gap"] > 0:
                t += s["gap"]
                points.append((t, start))
        t_in = 1.875 * s["travel"] / s["peak_speed"]
        t += t_in
        points.append((t, lean))
        if s["dwell"] > 0:
            t += s["dwell"]
            points.append((t, lean))
        t += 1.875 * s["travel"] / max(s["peak_speed"], g.retreat_speed)  # people step back briskly
        points.append((t, start))
        info.update({f"head.a[{k}].{key}": s[key] for key in ("link", "side", "peak_speed", "lean_depth", "dwell",
                                                               "travel")})
    if t > duration - g.leave_by:
        return None
    wps, last = [], -1.0
    for tk, p in points:
        tk = round(tk, 3)
        if tk <= last:  # rounding merged two instants: keep the timeline strictly increasing
            tk = round(last + 0.001, 3)
        wps.append({"t": tk, "position": [float(x) for x in p]})
        last = tk
    return wps, info


def _transit(points: list[tuple[float, np.ndarray]], goal: np.ndarray, t: float, g: HeadGen) -> float:
    """From the last point to `goal` around the robot (out to park_radius, along an arc about the base's
    z axis, back in), each piece a minimum-jerk segment at transit_speed; appends the waypoints, returns
    the arrival time."""
    p0 = points[-1][1]
    r = max(float(np.hypot(*p0[:2])), float(np.hypot(*goal[:2])), g.park_radius)
    th0, th1 = math.atan2(p0[1], p0[0]), math.atan2(goal[1], goal[0])
    dth = (th1 - th0 + math.pi) % (2 * math.pi) - math.pi
    steps = max(1, int(math.ceil(abs(dth) / (math.pi / 4))))
    path = [np.array([r * math.cos(th0 + dth * i / steps), r * math.sin(th0 + dth * i / steps),
                      p0[2] + (goal[2] - p0[2]) * i / steps]) for i in range(steps + 1)]
    prev = p0
    for p in [*path, goal]:
        dist = float(np.linalg.norm(p - prev))
        if dist < 1e-3:
            continue
        t += max(0.05, 1.875 * dist / g.transit_speed)
        points.append((t, p))
        prev = p
    return t


# ---- generator tables ----------------------------------------------------------------------------

def _start_gen(v: Any, model: Any, err: Callable[[str, str], ScenarioError]) -> StartGen:
    k = "generate.start"
    _keys(v, k, {"mode"}, {"centres", "spread", "margin", "table_clearance", "min_manipulability", "max_tries"}, err)
    mode = v["mode"]
    if mode not in ("uniform", "around"):
        raise err(f"{k}.mode", f"must be \"uniform\" or \"around\", got {mode!r}")
    margin = _number(v.get("margin", 0.1), f"{k}.margin", err, ge=0.0)
    centres: list[tuple[float, ...]] = []
    if mode == "around":
        raw = v.get("centres")
        if not isinstance(raw, list) or not raw:
            raise err(f"{k}.centres", "mode \"around\" needs a non-empty array of 7-number postures")
        names = list(model.joint_names)
        for i, c in enumerate(raw):
            if not isinstance(c, list) or len(c) != 7:
                raise err(f"{k}.centres[{i}]", f"must be an array of 7 numbers, got {scn._describe(c)}")
            q = [_number(x, f"{k}.centres[{i}][{j}]", err) for j, x in enumerate(c)]
            for j, (x, lo, hi) in enumerate(zip(q, model.q_min, model.q_max)):
                if not lo + margin <= x <= hi - margin:
                    raise err(f"{k}.centres[{i}][{j}]", f"{x} is not inside the limits of {names[j]} "
                              f"[{lo}, {hi}] with the margin {margin}")
            centres.append(tuple(q))
    return StartGen(mode, tuple(centres), parse_dist(v.get("spread", 0.0), f"{k}.spread", err), margin,
                    _number(v.get("table_clearance", 0.02), f"{k}.table_clearance", err),
                    _number(v.get("min_manipulability", 0.01), f"{k}.min_manipulability", err, ge=0.0),
                    _tries(v, k, err))


def _task_gen(v: Any, err: Callable[[str, str], ScenarioError]) -> TaskGen:
    k = "generate.task"
    _keys(v, k, {"box_min", "box_max"}, {"waypoints", "rpy", "start", "peak_speed", "hold", "min_segment",
                                         "max_tries"}, err)
    bmin = _vec(v["box_min"], f"{k}.box_min", 3, err)
    bmax = _vec(v["box_max"], f"{k}.box_max", 3, err)
    for a in range(3):
        if not bmin[a] <= bmax[a]:
            raise err(f"{k}.box_max[{a}]", f"must be >= box_min[{a}] {bmin[a]}, got {bmax[a]}")
    count = parse_dist(v.get("waypoints", 1), f"{k}.waypoints", err)
    if count.kind not in ("const", "integer", "choice") or not all(
            isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in _values(count)):
        raise err(f"{k}.waypoints", "must be an integer >= 1 or {integer = [lo, hi]} with lo >= 1")
    rpy = _vec(v["rpy"], f"{k}.rpy", 3, err) if "rpy" in v else None
    peak = parse_dist(v.get("peak_speed", 0.2), f"{k}.peak_speed", err)
    _positive(peak, f"{k}.peak_speed", err)
    return TaskGen(bmin, bmax, count, rpy,  # type: ignore[arg-type]
                   _nonneg(parse_dist(v.get("start", 0.5), f"{k}.start", err), f"{k}.start", err), peak,
                   _nonneg(parse_dist(v.get("hold", 0.5), f"{k}.hold", err), f"{k}.hold", err),
                   _number(v.get("min_segment", 0.5), f"{k}.min_segment", err, gt=0.0), _tries(v, k, err))


def _driven_part(sc: scn.Scenario, g: HeadGen,
                 err: Callable[[str, str], ScenarioError] | None = None) -> tuple[scn.Person, scn.BodyPart]:
    """The person and part that [generate.head] steers: the [head], or generate.head.person / .part."""
    def fail(key: str, msg: str) -> ScenarioError:
        return err(key, msg) if err is not None else ScenarioError(f"{sc.path}: {key}: {msg}")

    if g.person is None:
        if sc.head is None:
            raise fail("generate.head.person", "the base has no [head]: name the [[people]] entry to move")
        return sc.people[0], sc.people[0].parts[0]
    person = next((p for p in sc.people if p.name == g.person and not (p is sc.people[0] and sc.head)), None)
    if person is None:
        raise fail("generate.head.person", f"no [[people]] entry named {g.person!r} in the base")
    part = next((b for b in person.parts if b.name == g.part), None)
    if part is None:
        raise fail("generate.head.part", f"{g.person} has no part {g.part!r} (parts: {', '.join(b.name for b in person.parts)})")
    return person, part


def _person_index(doc: dict[str, Any], name: str) -> int:
    return next(i for i, p in enumerate(doc.get("people", [])) if p.get("name") == name)


def _head_gen(v: Any, model: Any, err: Callable[[str, str], ScenarioError]) -> HeadGen:
    k = "generate.head"
    _keys(v, k, set(), {"links", "sides", "jitter", "approaches", "start", "peak_speed", "travel", "lean_depth",
                        "dwell", "gap", "along", "transit_speed", "retreat_speed", "park_radius", "leave_by",
                        "max_tries", "person", "part"}, err)
    for key in ("person", "part"):
        if key in v and not isinstance(v[key], str):
            raise err(f"{k}.{key}", f"must be a string, got {scn._type(v[key])}")
    links_all = tuple(c["link"] for c in model.capsules())
    links = _names(v.get("links", "all"), f"{k}.links", links_all, err)
    sides = _names(v.get("sides", "all"), f"{k}.sides", tuple(SIDES), err)
    count = parse_dist(v.get("approaches", 1), f"{k}.approaches", err)
    if count.kind not in ("const", "integer", "choice") or not all(
            isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in _values(count)):
        raise err(f"{k}.approaches", "must be an integer >= 1 or {integer = [lo, hi]} with lo >= 1")
    d = {key: parse_dist(v.get(key, default), f"{k}.{key}", err) for key, default in (
        ("start", 0.5), ("peak_speed", 0.5), ("travel", 0.4), ("lean_depth", 0.0), ("dwell", 0.5), ("gap", 0.2),
        ("along", {"uniform": [0.0, 1.0]}))}
    for key in ("peak_speed", "travel"):
        _positive(d[key], f"{k}.{key}", err)
    for key in ("start", "dwell", "gap"):
        _nonneg(d[key], f"{k}.{key}", err)
    return HeadGen(links, sides, _number(v.get("jitter", 0.3), f"{k}.jitter", err, ge=0.0), count, d["start"],
                   d["peak_speed"], d["travel"], d["lean_depth"], d["dwell"], d["gap"], d["along"],
                   _number(v.get("transit_speed", 1.0), f"{k}.transit_speed", err, gt=0.0),
                   _number(v.get("retreat_speed", 0.0), f"{k}.retreat_speed", err, ge=0.0),
                   _number(v.get("park_radius", 0.9), f"{k}.park_radius", err, gt=0.0),
                   _number(v.get("leave_by", 0.0), f"{k}.leave_by", err, ge=0.0), _tries(v, k, err),
                   v.get("person"), v.get("part", "head"))


# ---- helpers -------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def _model(urdf: str, tip: str) -> Any:
    import nscbf

    return nscbf.RobotModel.from_urdf(urdf, tip=tip)


def _with_identity(doc: dict[str, Any], family_name: str, index: int) -> dict[str, Any]:
    """The base with the episode's name (<family>-<index>) and a placeholder seed, so that it validates."""
    sc = doc.setdefault("scenario", {})
    if isinstance(sc, dict):
        sc["name"] = f"{family_name}-{index:06d}"
        sc.setdefault("seed", 0)
    return doc


def _flatten_params(raw: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """[params] keys may be quoted dotted paths ("head.radius") or nested tables ([params.head]);
    a table with a distribution key (or any array value, a misspelt one) is a leaf."""
    out = []
    for k, v in raw.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not any(d in v for d in DISTRIBUTIONS) and not any(
                isinstance(x, list) for x in v.values()):
            out.extend(_flatten_params(v, key + "."))
        else:
            out.append((key, v))
    return out


def _split_path(key: str) -> list[str | int]:
    parts: list[str | int] = []
    for part in key.split("."):
        m = _PATH_PART.match(part)
        if not m:
            raise ValueError(part)
        parts.append(m.group(1))
        parts.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return parts


def _check_path(base: dict[str, Any], key: str, where: str, err: Callable[[str, str], ScenarioError]) -> None:
    """The path names a key of the base (its last table key may be new: e.g. an omitted controller setting)."""
    try:
        parts = _split_path(key)
    except ValueError as e:
        raise err(where, f"not a dotted path like head.radius or task.waypoints[1].position[2] (at {e})") from None
    node: Any = base
    for i, p in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(p, int):
            if not isinstance(node, list) or p >= len(node):
                raise err(where, f"index [{p}] is not in the base (its array has {len(node) if isinstance(node, list) else 0} items)")
            node = node[p]
        else:
            if not isinstance(node, dict):
                raise err(where, f"{p!r} is below a value that is not a table in the base")
            if p not in node:
                if last or parts[0] == "controller":
                    return  # a new key: the scenario's own validation judges it
                raise err(where, f"{p!r} is not in the base")
            node = node[p]


def _set_path(doc: dict[str, Any], key: str, value: Any) -> None:
    parts = _split_path(key)
    node: Any = doc
    for p in parts[:-1]:
        node = node.setdefault(p, {}) if isinstance(p, str) else node[p]
    node[parts[-1]] = value


def _keys(v: Any, key: str, required: set[str], optional: set[str],
          err: Callable[[str, str], ScenarioError]) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise err(key, f"must be a table, got {scn._type(v)}")
    for k in v:
        if k not in required | optional:
            raise err(f"{key}.{k}" if key else k, f"unknown key (allowed here: {', '.join(sorted(required | optional))})")
    for k in sorted(required):
        if k not in v:
            raise err(f"{key}.{k}" if key else k, "missing")
    return v


def _number(v: Any, key: str, err: Callable[[str, str], ScenarioError], *, gt: float | None = None,
            ge: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise err(key, f"must be a finite number, got {v!r}")
    if gt is not None and not v > gt:
        raise err(key, f"must be > {gt}, got {v}")
    if ge is not None and not v >= ge:
        raise err(key, f"must be >= {ge}, got {v}")
    return float(v)


def _vec(v: Any, key: str, n: int, err: Callable[[str, str], ScenarioError]) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise err(key, f"must be an array of {n} numbers, got {scn._describe(v)}")
    return tuple(_number(x, f"{key}[{i}]", err) for i, x in enumerate(v))


def _finite(v: Any, key: str, err: Callable[[str, str], ScenarioError]) -> None:
    if isinstance(v, float) and not math.isfinite(v):
        raise err(key, f"must be finite, got {v}")
    if isinstance(v, list):
        for i, x in enumerate(v):
            _finite(x, f"{key}[{i}]", err)
    if isinstance(v, dict):
        for k, x in v.items():
            _finite(x, f"{key}.{k}", err)


def _values(d: Dist) -> tuple[Any, ...]:
    return d.args if d.kind in ("const", "choice") else tuple(d.args)


def _positive(d: Dist, key: str, err: Callable[[str, str], ScenarioError]) -> Dist:
    lo = d.value(0.0) if d.kind != "choice" else min(d.args)
    if d.kind == "normal" and (d.lo is None or d.lo <= 0) or not (isinstance(lo, (int, float)) and lo > 0):
        raise err(key, "must be > 0 over its whole range (a normal needs min > 0)")
    return d


def _nonneg(d: Dist, key: str, err: Callable[[str, str], ScenarioError]) -> Dist:
    lo = d.value(0.0) if d.kind != "choice" else min(d.args)
    if d.kind == "normal" and (d.lo is None or d.lo < 0) or not (isinstance(lo, (int, float)) and lo >= 0):
        raise err(key, "must be >= 0 over its whole range (a normal needs min >= 0)")
    return d


def _names(v: Any, key: str, allowed: tuple[str, ...], err: Callable[[str, str], ScenarioError]) -> tuple[str, ...]:
    if v == "all":
        return allowed
    if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
        raise err(key, f"must be \"all\" or a non-empty array of names from {', '.join(allowed)}")
    for i, x in enumerate(v):
        if x not in allowed:
            raise err(f"{key}[{i}]", f"unknown {x!r} (choose from {', '.join(allowed)})")
    return tuple(v)


def _tries(v: dict[str, Any], key: str, err: Callable[[str, str], ScenarioError]) -> int:
    n = v.get("max_tries", 100)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise err(f"{key}.max_tries", f"must be an integer >= 1, got {n!r}")
    return n


def _rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """The rotation of a waypoint's rpy, as the runner's trajectory interprets it."""
    import mujoco

    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, quat_from_rpy(rpy))
    return out.reshape(3, 3)
