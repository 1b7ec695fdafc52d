"""Scenario files (TOML) loaded into frozen dataclasses; every problem is a ScenarioError that names the
file and the dotted key. The schema is documented in docs/scenarios.md; scenarios/join_boxes.toml
comments every key.

`load(path)` checks the file itself (keys, types, values, times). `check_against_model(...)` (called by
the runner before any output is written) checks what needs the robot: the URDF loads, the tip exists,
q0 is within the joint limits, and the [controller] table is accepted by the native controller.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

from nscbf.errors import ScenarioError

VARIANTS = ("ns_qp", "no_qp", "no_ns")
RESERVED_GEOM_NAMES = ("table", "head", "ee_reference")  # geoms the plant adds itself
#: Every position (waypoints, boxes) lies within this distance of the robot's base on each axis (m): the
#: Panda reaches 0.86 m, and values beyond it are typos that would overflow the references (1e300 squared).
WORKSPACE_BOUND_M = 10.0
#: Box sizes (full extent, m): MuJoCo refuses sizes below its mjMINVAL (1e-15); a visual box smaller than
#: a micrometre or larger than the workspace is a typo.
BOX_SIZE_RANGE_M = (1e-6, 2 * WORKSPACE_BOUND_M)
#: The head's radii (m): below a millimetre is a typo (5e-324 passes "> 0"), above a metre no head.
HEAD_RADIUS_RANGE_M = (1e-3, 1.0)
MAX_PEOPLE = 4
#: ISO/TS 15066 body regions a part can belong to (nscbf.severity holds their limits)
BODY_REGIONS = ("skull", "face", "neck", "back", "chest", "abdomen", "pelvis", "upper_arm", "lower_arm",
                "hand", "thigh", "lower_leg")
PREDICTIONS = ("hold", "extrapolate")


@dataclass(frozen=True)
class Waypoint:
    """A timed waypoint; `rpy` is None when the waypoint keeps the previous orientation (or has none)."""

    t: float
    position: tuple[float, float, float]
    rpy: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Robot:
    urdf: Path  # resolved against the scenario file's folder
    tip: str
    q0: tuple[float, ...]


@dataclass(frozen=True)
class Head:
    radius: float  # r_o (m): the protective radius the controller and the truth barrier use
    contact_radius: float  # radius of MuJoCo's head sphere (m), <= radius: what can physically touch
    waypoints: tuple[Waypoint, ...]


@dataclass(frozen=True)
class PartKey:
    """A body part's pose at time t, relative to its person's root in the person's frame (x forward,
    y left, z up; m): the segment a-b of a capsule, or a == b, the centre of a sphere."""

    t: float
    a: tuple[float, float, float]
    b: tuple[float, float, float]


@dataclass(frozen=True)
class BodyPart:
    name: str
    shape: str  # "sphere" or "capsule"
    radius: float  # protective radius (m): what the controller and the truth barrier use
    contact_radius: float  # radius MuJoCo collides (m), <= radius
    region: str  # ISO/TS 15066 body region (contact severity)
    keys: tuple[PartKey, ...]  # the first at t = 0 (the rest posture), then key frames; min-jerk between

    @property
    def length(self) -> float:
        k = self.keys[0]
        return math.dist(k.a, k.b)


@dataclass(frozen=True)
class Person:
    name: str
    root: tuple[Waypoint, ...]  # root path (min-jerk); parts are placed relative to it
    parts: tuple[BodyPart, ...]
    yaw: float = 0.0  # rad about world z: the person frame's x (forward) axis; part poses are in that frame


@dataclass(frozen=True)
class SensorSpec:
    """What the obstacle sensor (a skeleton tracker) and the joint encoders deliver to the controller."""

    rate_hz: float | None = None  # obstacle updates per second; None: every control tick
    latency_s: float = 0.0  # from capture to the controller
    position_noise_m: float = 0.0  # std of the Gaussian noise on every part's position (per axis)
    part_noise_m: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))  # per part name
    velocity_noise_m_s: float = 0.0  # std of the noise on the tracker's velocity estimate (per axis)
    dropout_probability: float = 0.0  # per update and part: a dropout burst starts
    dropout_updates: int = 1  # length of a burst in updates
    prediction: str = "hold"  # between updates: hold the last sample or extrapolate with its velocity
    joint_position_noise_rad: float = 0.0
    joint_velocity_noise_rad_s: float = 0.0

    @property
    def exact(self) -> bool:
        return self == SensorSpec()


@dataclass(frozen=True)
class PlantMismatch:
    """How the simulated robot differs from the controller's nominal model (the plant only), and what it
    does when a joint exceeds its speed limit or passes its position limit, into MuJoCo's stop (`reflex`:
    "log" counts and logs it on /log and goes on, so that the metrics cover the whole episode; "stop" ends
    the episode with an error, as libfranka's reflex stops the robot)."""

    payload_mass_kg: float = 0.0
    payload_com: tuple[float, float, float] = (0.0, 0.0, 0.0)  # in the flange frame panda_link8 (m)
    link_mass_scale: tuple[float, ...] = (1.0,) * 7  # panda_link1..7 mass and inertia factors
    joint_friction_nm: tuple[float, ...] = (0.0,) * 7  # MuJoCo frictionloss per joint (Nm)
    armature: tuple[float, ...] = (0.0,) * 7  # reflected rotor inertia per joint (kg m^2)
    reflex: str = "log"  # one of REFLEXES


#: `[plant] reflex`: what the plant does when a joint exceeds its speed or position limit (the Panda's reflex).
REFLEXES = ("log", "stop")


@dataclass(frozen=True)
class Box:
    """A visual (non-colliding) box of the assembly: centre position and full size in m, in the frame of
    `attach` ("world", or a robot frame such as panda_hand_tcp for a part the robot holds)."""

    name: str
    position: tuple[float, float, float]
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    attach: str = "world"


@dataclass(frozen=True)
class Scenario:
    path: Path
    text: str  # the file's full text (recorded as metadata)
    name: str
    description: str
    duration: float  # s
    seed: int
    control_rate_hz: int
    robot: Robot
    task: tuple[Waypoint, ...]  # the task starts at FK(q0) at t = 0; these follow
    head: Head | None  # the legacy [head] table; also people[0]: a person "operator" whose one part is a sphere "head"
    boxes: tuple[Box, ...]
    controller: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    expect: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    people: tuple[Person, ...] = ()
    sensor: SensorSpec = SensorSpec()
    plant: PlantMismatch = PlantMismatch()

    @property
    def parts(self) -> list[tuple[Person, BodyPart]]:
        """Every body part of every person, in the order the truth and the metrics report them."""
        return [(p, b) for p in self.people for b in p.parts]

    @property
    def part_names(self) -> list[str]:
        """"person/part" for each of `parts`."""
        return [f"{p.name}/{b.name}" for p, b in self.parts]

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz

    @property
    def steps(self) -> int:
        return int(round(self.duration * self.control_rate_hz))

    def controller_settings(self, variant: str) -> dict[str, Any]:
        """A fresh, mutable copy of the [controller] table with the variant set."""
        settings = copy.deepcopy(_thaw(self.controller))
        settings["variant"] = variant
        return settings


class _Ctx:
    """Carries the file name into every error."""

    def __init__(self, path: Path, key_prefix: str = "") -> None:
        self.path = path
        self.key_prefix = key_prefix  # e.g. "base." when the scenario is a table inside a family file

    def error(self, key: str, msg: str) -> ScenarioError:
        key = self.key_prefix + key if key else self.key_prefix.rstrip(".")
        return ScenarioError(f"{self.path}: {key}: {msg}" if key else f"{self.path}: {msg}")

    def table(self, value: Any, key: str, required: set[str], optional: set[str]) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.error(key, f"must be a table, got {_type(value)}")
        for k in value:
            if k not in required | optional:
                allowed = ", ".join(sorted(required | optional))
                raise self.error(_join(key, k), f"unknown key (allowed here: {allowed})")
        for k in sorted(required):
            if k not in value:
                raise self.error(_join(key, k), "missing")
        return value

    def any_table(self, value: Any, key: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.error(key, f"must be a table, got {_type(value)}")
        return value

    def number(self, value: Any, key: str, *, gt: float | None = None, ge: float | None = None,
               le: float | None = None) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"must be a number, got {_type(value)}")
        x = float(value)
        if not math.isfinite(x):
            raise self.error(key, f"must be finite, got {x}")
        if gt is not None and not x > gt:
            raise self.error(key, f"must be > {gt}, got {x}")
        if ge is not None and not x >= ge:
            raise self.error(key, f"must be >= {ge}, got {x}")
        if le is not None and not x <= le:
            raise self.error(key, f"must be <= {le}, got {x}")
        return x

    def integer(self, value: Any, key: str, *, ge: int | None = None, le: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"must be an integer, got {_type(value)}")
        if ge is not None and value < ge or le is not None and value > le:
            raise self.error(key, f"must be in [{ge}, {le}], got {value}")
        return value

    def string(self, value: Any, key: str) -> str:
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {_type(value)}")
        return value

    def vector(self, value: Any, key: str, n: int, **bounds: float) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != n:
            raise self.error(key, f"must be an array of {n} numbers, got {_describe(value)}")
        return tuple(self.number(x, f"{key}[{i}]", **bounds) for i, x in enumerate(value))

    def waypoints(self, value: Any, key: str, *, with_rpy: bool, t_min: float, t_max: float,
                  t_min_inclusive: bool, allow_empty: bool = False) -> tuple[Waypoint, ...]:
        if not isinstance(value, list) or (not value and not allow_empty):
            kind = "an array" if allow_empty else "a non-empty array"
            raise self.error(key, f"must be {kind} of tables, got {_describe(value)}")
        out: list[Waypoint] = []
        for i, w in enumerate(value):
            wk = f"{key}[{i}]"
            self.table(w, wk, {"t", "position"}, {"rpy"} if with_rpy else set())
            t = self.number(w["t"], f"{wk}.t", le=t_max)
            if out and t <= out[-1].t:
                raise self.error(f"{wk}.t", f"must be greater than the previous waypoint's {out[-1].t}")
            if not out and (t < t_min or (t == t_min and not t_min_inclusive)):
                op = ">=" if t_min_inclusive else ">"
                raise self.error(f"{wk}.t", f"must be {op} {t_min}, got {t}")
            pos = self.vector(w["position"], f"{wk}.position", 3, ge=-WORKSPACE_BOUND_M, le=WORKSPACE_BOUND_M)
            rpy = self.vector(w["rpy"], f"{wk}.rpy", 3) if "rpy" in w else None
            out.append(Waypoint(t, pos, rpy))  # type: ignore[arg-type]
        return tuple(out)


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file (no robot model needed)."""
    path = Path(path)
    ctx = _Ctx(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ctx.error("", f"cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ctx.error("", f"not UTF-8 text: {e}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ctx.error("", f"not valid TOML: {e}") from None
    return from_dict(doc, path, text)


def from_dict(doc: dict[str, Any], path: Path, text: str, key_prefix: str = "") -> Scenario:
    """Validates a scenario already parsed from TOML. `path` names it in errors and anchors relative paths
    (robot.urdf); `key_prefix` is put before every key in errors (a scenario that is a table of a bigger
    file, such as a campaign family's [base]); `text` is what gets recorded."""
    ctx = _Ctx(path, key_prefix)
    ctx.table(doc, "", {"scenario", "robot", "task", "controller"},
              {"head", "people", "scene", "expect", "sensor", "plant"})
    if "head" not in doc and "people" not in doc:
        raise ctx.error("people", "missing (a scene needs [head] or at least one [[people]])")

    sc = ctx.table(doc["scenario"], "scenario", {"name", "duration", "seed"},
                   {"description", "control_rate_hz"})
    name = ctx.string(sc["name"], "scenario.name")
    if not name or not all(c.isalnum() or c in "_-" for c in name):
        raise ctx.error("scenario.name", f"must be non-empty letters, digits, '_' or '-' (it names the output files), got {name!r}")
    description = ctx.string(sc.get("description", ""), "scenario.description")
    duration = ctx.number(sc["duration"], "scenario.duration", gt=0.0, le=3600.0)
    seed = ctx.integer(sc["seed"], "scenario.seed", ge=0, le=2**63 - 1)
    rate = ctx.integer(sc.get("control_rate_hz", 1000), "scenario.control_rate_hz", ge=100, le=10000)
    if abs(duration * rate - round(duration * rate)) > 1e-6:
        raise ctx.error("scenario.duration", f"must be a whole number of control periods (1/{rate} s), got {duration}")

    rb = ctx.table(doc["robot"], "robot", {"urdf", "q0"}, {"tip"})
    urdf = (path.parent / ctx.string(rb["urdf"], "robot.urdf")).resolve()
    if not urdf.is_file():
        raise ctx.error("robot.urdf", f"no such file: {urdf}")
    tip = ctx.string(rb.get("tip", "panda_link8"), "robot.tip")
    q0 = ctx.vector(rb["q0"], "robot.q0", 7)

    tk = ctx.table(doc["task"], "task", {"waypoints"}, set())
    # an empty list holds the start pose FK(q0)
    task = ctx.waypoints(tk["waypoints"], "task.waypoints", with_rpy=True, t_min=0.0, t_max=duration,
                         t_min_inclusive=False, allow_empty=True)

    head: Head | None = None
    people: list[Person] = []
    if "head" in doc:
        hd = ctx.table(doc["head"], "head", {"radius", "waypoints"}, {"contact_radius"})
        r_min, r_max = HEAD_RADIUS_RANGE_M
        r_o = ctx.number(hd["radius"], "head.radius", ge=r_min, le=r_max)
        head = Head(
            radius=r_o,
            contact_radius=ctx.number(hd.get("contact_radius", r_o), "head.contact_radius", ge=r_min, le=r_o),
            waypoints=ctx.waypoints(hd["waypoints"], "head.waypoints", with_rpy=False, t_min=0.0,
                                    t_max=duration, t_min_inclusive=True),
        )
        zero = (0.0, 0.0, 0.0)
        people.append(Person("operator", head.waypoints, (BodyPart(
            "head", "sphere", head.radius, head.contact_radius, "skull", (PartKey(0.0, zero, zero),)),)))
    if "people" in doc:
        people.extend(_people(ctx, doc["people"], duration, taken=[p.name for p in people]))
    if len(people) > MAX_PEOPLE:
        raise ctx.error("people", f"at most {MAX_PEOPLE} people (with [head] counted as one), got {len(people)}")
    sensor = _sensor(ctx, doc["sensor"], [f"{p.name}/{b.name}" for p in people for b in p.parts]) \
        if "sensor" in doc else SensorSpec()
    plant = _plant(ctx, doc["plant"]) if "plant" in doc else PlantMismatch()

    boxes: list[Box] = []
    if "scene" in doc:
        sn = ctx.table(doc["scene"], "scene", set(), {"boxes"})
        raw = sn.get("boxes", [])
        if not isinstance(raw, list):
            raise ctx.error("scene.boxes", f"must be an array of tables, got {_describe(raw)}")
        for i, b in enumerate(raw):
            bk = f"scene.boxes[{i}]"
            ctx.table(b, bk, {"name", "position", "size"}, {"rgba", "attach"})
            boxes.append(Box(
                name=ctx.string(b["name"], f"{bk}.name"),
                position=ctx.vector(b["position"], f"{bk}.position", 3, ge=-WORKSPACE_BOUND_M,  # type: ignore[arg-type]
                                    le=WORKSPACE_BOUND_M),
                size=ctx.vector(b["size"], f"{bk}.size", 3, ge=BOX_SIZE_RANGE_M[0], le=BOX_SIZE_RANGE_M[1]),  # type: ignore[arg-type]
                rgba=ctx.vector(b.get("rgba", [0.8, 0.2, 0.2, 1.0]), f"{bk}.rgba", 4, ge=0.0, le=1.0),  # type: ignore[arg-type]
                attach=ctx.string(b.get("attach", "world"), f"{bk}.attach"),
            ))
        names = [b.name for b in boxes]
        for i, n in enumerate(names):
            if n in names[:i] or n in RESERVED_GEOM_NAMES:
                raise ctx.error(f"scene.boxes[{i}].name", f"{n!r} is taken (names must be unique and not one of "
                                f"{', '.join(RESERVED_GEOM_NAMES)})")

    controller = ctx.any_table(doc["controller"], "controller")
    if "variant" in controller:
        raise ctx.error("controller.variant", "is chosen on the command line (--variant), not in the file")
    _check_finite(ctx, controller, "controller")

    # [expect]: metric = "condition" for the method (ns_qp); [expect.<variant>] sub-tables for the others.
    # The conditions themselves are parsed by nscbf.check, which owns their grammar.
    expect: dict[str, Any] = {}
    if "expect" in doc:
        ex = ctx.any_table(doc["expect"], "expect")
        for k, v in ex.items():
            if isinstance(v, dict):
                if k not in VARIANTS:
                    raise ctx.error(f"expect.{k}", f"unknown variant sub-table (choose from {', '.join(VARIANTS)})")
                expect[k] = MappingProxyType({m: ctx.string(c, f"expect.{k}.{m}") for m, c in v.items()})
            else:
                expect[k] = ctx.string(v, f"expect.{k}")

    return Scenario(
        path=path, text=text, name=name, description=description, duration=duration, seed=seed,
        control_rate_hz=rate, robot=Robot(urdf=urdf, tip=tip, q0=q0), task=task, head=head,
        boxes=tuple(boxes), controller=_freeze(controller), expect=MappingProxyType(expect),
        people=tuple(people), sensor=sensor, plant=plant,
    )


# ---- people ------------------------------------------------------------------------------------

def _people(ctx: _Ctx, raw: Any, duration: float, taken: list[str]) -> list[Person]:
    from nscbf.people import BODIES  # the preset bodies live with the rest of the people code

    if not isinstance(raw, list) or not raw:
        raise ctx.error("people", f"must be a non-empty array of tables ([[people]]), got {_describe(raw)}")
    out: list[Person] = []
    for i, pr in enumerate(raw):
        pk = f"people[{i}]"
        ctx.table(pr, pk, {"name", "root"}, {"body", "parts", "poses", "yaw"})
        name = ctx.string(pr["name"], f"{pk}.name")
        if not name or not all(c.isalnum() or c in "_-" for c in name):
            raise ctx.error(f"{pk}.name", f"must be non-empty letters, digits, '_' or '-', got {name!r}")
        if name in taken + [p.name for p in out]:
            raise ctx.error(f"{pk}.name", f"{name!r} is taken (people's names must be unique)")
        root = ctx.waypoints(pr["root"], f"{pk}.root", with_rpy=False, t_min=0.0, t_max=duration,
                             t_min_inclusive=True)
        parts: dict[str, dict[str, Any]] = {}  # name -> raw part table, preset first, then the file's
        where: dict[str, str] = {}
        if "body" in pr:
            body = ctx.string(pr["body"], f"{pk}.body")
            if body not in BODIES:
                raise ctx.error(f"{pk}.body", f"unknown body {body!r} (choose from {', '.join(BODIES)})")
            for part in BODIES[body]:
                parts[part["name"]] = dict(part)
                where[part["name"]] = f"{pk}.body"
        raw_parts = pr.get("parts", [])
        if not isinstance(raw_parts, list):
            raise ctx.error(f"{pk}.parts", f"must be an array of tables, got {_describe(raw_parts)}")
        for j, bp in enumerate(raw_parts):
            bk = f"{pk}.parts[{j}]"
            if "name" not in ctx.any_table(bp, bk):
                raise ctx.error(f"{bk}.name", "missing")
            part_name = ctx.string(bp["name"], f"{bk}.name")
            if part_name in parts and where[part_name] != f"{pk}.body":
                raise ctx.error(f"{bk}.name", f"{part_name!r} is taken (part names must be unique per person)")
            parts[part_name] = bp  # a preset part of the same name is replaced as a whole
            where[part_name] = bk
        if not parts:
            raise ctx.error(f"{pk}.parts", "a person needs at least one part (or a body preset)")
        if len(parts) > 16:
            raise ctx.error(f"{pk}.parts", f"at most 16 parts per person, got {len(parts)}")
        # posture key frames: [[people.poses]] t = ..., parts = { hand_r = { position = [...] }, ... }
        extra: dict[str, list[tuple[str, dict[str, Any]]]] = {n: [] for n in parts}
        poses = pr.get("poses", [])
        if not isinstance(poses, list):
            raise ctx.error(f"{pk}.poses", f"must be an array of tables, got {_describe(poses)}")
        for j, pose in enumerate(poses):
            ok = f"{pk}.poses[{j}]"
            ctx.table(pose, ok, {"t", "parts"}, set())
            t = ctx.number(pose["t"], f"{ok}.t", gt=0.0, le=duration)
            for part_name, key in ctx.any_table(pose["parts"], f"{ok}.parts").items():
                if part_name not in parts:
                    raise ctx.error(f"{ok}.parts.{part_name}", f"no such part of {name} (parts: {', '.join(parts)})")
                extra[part_name].append((f"{ok}.parts.{part_name}", {"t": t, **ctx.any_table(key, f"{ok}.parts.{part_name}")}))
        yaw = ctx.number(pr.get("yaw", 0.0), f"{pk}.yaw", ge=-2 * math.pi, le=2 * math.pi)
        out.append(Person(name, root, tuple(
            _part(ctx, where[n], bp, duration, extra[n]) for n, bp in parts.items()), yaw))
    return out


def _part(ctx: _Ctx, key: str, bp: dict[str, Any], duration: float,
          pose_keys: list[tuple[str, dict[str, Any]]]) -> BodyPart:
    shape = ctx.string(bp.get("shape", ""), f"{key}.shape")
    if shape not in ("sphere", "capsule"):
        raise ctx.error(f"{key}.shape", f"must be 'sphere' or 'capsule', got {shape!r}")
    pose_fields = {"position"} if shape == "sphere" else {"from", "to"}
    ctx.table(bp, key, {"name", "shape", "radius", "region"} | pose_fields, {"contact_radius", "keyframes"})
    r_min, r_max = HEAD_RADIUS_RANGE_M  # a body part's radii, like the head's
    radius = ctx.number(bp["radius"], f"{key}.radius", ge=r_min, le=r_max)
    contact = ctx.number(bp.get("contact_radius", radius), f"{key}.contact_radius", ge=r_min, le=radius)
    region = ctx.string(bp["region"], f"{key}.region")
    if region not in BODY_REGIONS:
        raise ctx.error(f"{key}.region", f"unknown body region {region!r} (choose from {', '.join(BODY_REGIONS)})")

    def pose(v: dict[str, Any], k: str, t: float) -> PartKey:
        if shape == "sphere":
            c = ctx.vector(v["position"], f"{k}.position", 3, ge=-5.0, le=5.0)
            return PartKey(t, c, c)  # type: ignore[arg-type]
        return PartKey(t, ctx.vector(v["from"], f"{k}.from", 3, ge=-5.0, le=5.0),  # type: ignore[arg-type]
                       ctx.vector(v["to"], f"{k}.to", 3, ge=-5.0, le=5.0))

    keys = [pose(bp, key, 0.0)]
    if shape == "capsule" and keys[0].a == keys[0].b:
        raise ctx.error(f"{key}.to", "must differ from `from` (a capsule of length 0 is a sphere: use shape = 'sphere')")
    raw_keys = bp.get("keyframes", [])
    if not isinstance(raw_keys, list):
        raise ctx.error(f"{key}.keyframes", f"must be an array of tables, got {_describe(raw_keys)}")
    timed = [(f"{key}.keyframes[{i}]", v) for i, v in enumerate(raw_keys)] + pose_keys
    parsed: list[PartKey] = []
    for k, v in timed:
        ctx.table(v, k, {"t"} | pose_fields, set())
        parsed.append(pose(v, k, ctx.number(v["t"], f"{k}.t", gt=0.0, le=duration)))
    order = sorted(range(len(parsed)), key=lambda i: parsed[i].t)
    for i in order:
        if parsed[i].t == keys[-1].t:
            raise ctx.error(f"{timed[i][0]}.t", f"two key frames of this part at t = {parsed[i].t}")
        length = math.dist(parsed[i].a, parsed[i].b)
        if shape == "capsule" and abs(length - math.dist(keys[0].a, keys[0].b)) > 0.01:
            raise ctx.error(timed[i][0], f"the capsule's length {length:.3f} m differs from its rest length "
                            f"{math.dist(keys[0].a, keys[0].b):.3f} m by more than 1 cm (a body part keeps its length)")
        keys.append(parsed[i])
    return BodyPart(ctx.string(bp["name"], f"{key}.name"), shape, radius, contact, region, tuple(keys))


def _sensor(ctx: _Ctx, raw: Any, part_names: list[str]) -> SensorSpec:
    k = "sensor"
    ctx.table(raw, k, set(), {"rate_hz", "latency_s", "position_noise_m", "part_noise_m", "velocity_noise_m_s",
                              "dropout_probability", "dropout_updates", "prediction",
                              "joint_position_noise_rad", "joint_velocity_noise_rad_s"})
    prediction = ctx.string(raw.get("prediction", "hold"), f"{k}.prediction")
    if prediction not in PREDICTIONS:
        raise ctx.error(f"{k}.prediction", f"must be one of {', '.join(PREDICTIONS)}, got {prediction!r}")
    per_part = ctx.any_table(raw.get("part_noise_m", {}), f"{k}.part_noise_m")
    for name in per_part:
        if name not in part_names:
            raise ctx.error(f"{k}.part_noise_m.{name}", f"no such part (write person/part: {', '.join(part_names)})")
    return SensorSpec(
        rate_hz=ctx.number(raw["rate_hz"], f"{k}.rate_hz", gt=0.0, le=10000.0) if "rate_hz" in raw else None,
        latency_s=ctx.number(raw.get("latency_s", 0.0), f"{k}.latency_s", ge=0.0, le=1.0),
        position_noise_m=ctx.number(raw.get("position_noise_m", 0.0), f"{k}.position_noise_m", ge=0.0, le=0.5),
        part_noise_m=MappingProxyType({n: ctx.number(v, f"{k}.part_noise_m.{n}", ge=0.0, le=0.5)
                                       for n, v in per_part.items()}),
        velocity_noise_m_s=ctx.number(raw.get("velocity_noise_m_s", 0.0), f"{k}.velocity_noise_m_s", ge=0.0, le=5.0),
        dropout_probability=ctx.number(raw.get("dropout_probability", 0.0), f"{k}.dropout_probability",
                                       ge=0.0, le=1.0),
        dropout_updates=ctx.integer(raw.get("dropout_updates", 1), f"{k}.dropout_updates", ge=1, le=10000),
        prediction=prediction,
        joint_position_noise_rad=ctx.number(raw.get("joint_position_noise_rad", 0.0),
                                            f"{k}.joint_position_noise_rad", ge=0.0, le=0.1),
        joint_velocity_noise_rad_s=ctx.number(raw.get("joint_velocity_noise_rad_s", 0.0),
                                              f"{k}.joint_velocity_noise_rad_s", ge=0.0, le=1.0),
    )


def _plant(ctx: _Ctx, raw: Any) -> PlantMismatch:
    k = "plant"
    ctx.table(raw, k, set(), {"payload_mass_kg", "payload_com", "link_mass_scale", "joint_friction_nm", "armature",
                              "reflex"})
    reflex = ctx.string(raw.get("reflex", "log"), f"{k}.reflex")
    if reflex not in REFLEXES:
        raise ctx.error(f"{k}.reflex", f"must be one of {', '.join(REFLEXES)}, got {reflex!r}")

    def per_joint(key: str, default: float, **bounds: float) -> tuple[float, ...]:
        v = raw.get(key, default)
        if isinstance(v, list):
            return ctx.vector(v, f"{k}.{key}", 7, **bounds)
        return (ctx.number(v, f"{k}.{key}", **bounds),) * 7

    return PlantMismatch(
        payload_mass_kg=ctx.number(raw.get("payload_mass_kg", 0.0), f"{k}.payload_mass_kg", ge=0.0, le=20.0),
        payload_com=ctx.vector(raw.get("payload_com", [0.0, 0.0, 0.0]), f"{k}.payload_com", 3,  # type: ignore[arg-type]
                               ge=-0.5, le=0.5),
        link_mass_scale=per_joint("link_mass_scale", 1.0, gt=0.0, le=10.0),
        joint_friction_nm=per_joint("joint_friction_nm", 0.0, ge=0.0, le=20.0),
        armature=per_joint("armature", 0.0, ge=0.0, le=1.0),
        reflex=reflex,
    )


def check_against_model(scenario: Scenario, model: Any, joint_names: list[str] | None = None) -> None:
    """What needs the robot model: q0 within the joint limits (the joint is named when not), every box
    attached to a frame of the robot and named unlike the URDF's collision geoms (MuJoCo's geom names)."""
    names = joint_names if joint_names is not None else list(model.joint_names)
    ctx = _Ctx(scenario.path)
    for i, (q, lo, hi) in enumerate(zip(scenario.robot.q0, model.q_min, model.q_max)):
        if not lo <= q <= hi:
            raise ctx.error(f"robot.q0[{i}]", f"{q} is outside the limits of {names[i]} [{lo}, {hi}]")
    frames = list(model.link_names)
    geoms = {c["name"] for c in model.capsules()}
    for i, box in enumerate(scenario.boxes):
        if box.attach != "world" and box.attach not in frames:
            raise ctx.error(f"scene.boxes[{i}].attach", f"unknown frame {box.attach!r} (world or one of "
                            f"{', '.join(frames)})")
        if box.name in geoms:
            raise ctx.error(f"scene.boxes[{i}].name", f"{box.name!r} is the name of a collision geom of "
                            f"{scenario.robot.urdf.name}; choose another")


def load_model(scenario: Scenario) -> Any:
    """The native RobotModel of the scenario; a bad URDF or tip is a ScenarioError naming robot.urdf/tip."""
    import nscbf

    ctx = _Ctx(scenario.path)
    try:
        model = nscbf.RobotModel.from_urdf(str(scenario.robot.urdf), tip=scenario.robot.tip)
    except ValueError as e:  # ModelError is a ValueError
        # the model's two tip errors say "unknown tip frame 'X'" and "tip frame 'X' is moved by ..."
        key = "robot.tip" if f"tip frame '{scenario.robot.tip}'" in str(e) else "robot.urdf"
        raise ctx.error(key, str(e)) from None
    check_against_model(scenario, model)
    return model


def make_controller(scenario: Scenario, model: Any, variant: str) -> Any:
    """The native Controller for one variant; settings errors become ScenarioErrors naming the file."""
    import nscbf

    if variant not in VARIANTS:
        raise ScenarioError(f"unknown variant {variant!r} (choose from {', '.join(VARIANTS)})")
    try:
        return nscbf.Controller(model, scenario.controller_settings(variant), scenario.dt)
    except ValueError as e:  # the binding's message starts with "controller.<key>: "
        raise ScenarioError(f"{scenario.path}: {e}") from None


def _join(key: str, k: str) -> str:
    return f"{key}.{k}" if key else k


def _type(v: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "an array",
            dict: "a table"}.get(type(v), type(v).__name__)


def _describe(v: Any) -> str:
    return f"an array of {len(v)}" if isinstance(v, list) else _type(v)


def _check_finite(ctx: _Ctx, v: Any, key: str) -> None:
    """TOML allows nan and inf; no setting may be either (the native side checks ranges)."""
    if isinstance(v, float) and not math.isfinite(v):
        raise ctx.error(key, f"must be finite, got {v}")
    if isinstance(v, dict):
        for k, x in v.items():
            _check_finite(ctx, x, f"{key}.{k}")
    if isinstance(v, list):
        for i, x in enumerate(v):
            _check_finite(ctx, x, f"{key}[{i}]")


def _freeze(v: Any) -> Any:
    if isinstance(v, dict):
        return MappingProxyType({k: _freeze(x) for k, x in v.items()})
    if isinstance(v, list):
        return tuple(_freeze(x) for x in v)
    return v


def _thaw(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _thaw(x) for k, x in v.items()}
    if isinstance(v, tuple):
        return [_thaw(x) for x in v]
    return v
