"""Scenario files: the shipped one loads; every kind of bad input is a ScenarioError naming the file
and the dotted key."""

from pathlib import Path

import numpy as np
import pytest

from nscbf import scenario as scn
from nscbf.errors import ScenarioError

from conftest import REPO, URDF

BASE = f"""\
[scenario]
name = "tiny"
duration = 1.0
seed = 3

[robot]
urdf = "{URDF}"
tip = "panda_hand_tcp"
q0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]

[task]
waypoints = [
  {{ t = 0.5, position = [0.4, 0.0, 0.4], rpy = [3.14159, 0.0, 0.0] }},
  {{ t = 1.0, position = [0.4, 0.1, 0.4] }},
]

[head]
radius = 0.1
waypoints = [ {{ t = 0.0, position = [0.3, 0.5, 0.8] }}, {{ t = 1.0, position = [0.3, 0.4, 0.8] }} ]

[controller]
nullspace_stiffness = 10.0
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def edit(old: str, new: str) -> str:
    assert old in BASE, old
    return BASE.replace(old, new)


def test_shipped_scenario_loads() -> None:
    sc = scn.load(REPO / "scenarios" / "join_boxes.toml")
    assert sc.name == "join_boxes"
    assert sc.robot.urdf == URDF.resolve()  # relative to the scenario file
    assert sc.steps == round(sc.duration * 1000)
    assert [w.t for w in sc.task] == sorted(w.t for w in sc.task)
    assert sc.head.radius > 0
    assert dict(sc.expect)  # kept for issue 4


def test_base_loads_and_keeps_values(tmp_path: Path) -> None:
    sc = scn.load(write(tmp_path, BASE))
    assert sc.duration == 1.0 and sc.seed == 3 and sc.control_rate_hz == 1000
    assert sc.task[0].rpy == (3.14159, 0.0, 0.0) and sc.task[1].rpy is None
    assert sc.head.waypoints[1].position == (0.3, 0.4, 0.8)
    assert sc.controller_settings("no_qp") == {"nullspace_stiffness": 10.0, "variant": "no_qp"}
    with pytest.raises(TypeError):
        sc.controller["nullspace_stiffness"] = 1.0  # type: ignore[index]  # frozen


CASES = [
    # (old, new, key in the message, words in the message)
    ("seed = 3", "seed = 3\ncolour = 1", "scenario.colour", "unknown key"),
    ("[head]", "[heads]\nx = 1\n[head]", "heads", "unknown key"),
    ("duration = 1.0", "duration = -1.0", "scenario.duration", "> 0"),
    ("duration = 1.0", 'duration = "long"', "scenario.duration", "must be a number"),
    ("duration = 1.0", "duration = nan", "scenario.duration", "finite"),
    ("duration = 1.0", "duration = 1.0005", "scenario.duration", "whole number"),
    ("seed = 3", "seed = 3.5", "scenario.seed", "integer"),
    ("seed = 3", "seed = true", "scenario.seed", "integer"),
    ('name = "tiny"', 'name = "a b/c"', "scenario.name", "names the output files"),
    ('name = "tiny"\n', "", "scenario.name", "missing"),
    ("{ t = 1.0, position = [0.4, 0.1, 0.4] }", "{ t = 0.5, position = [0.4, 0.1, 0.4] }",
     "task.waypoints[1].t", "must be greater than the previous waypoint's 0.5"),
    ("t = 0.5, position = [0.4, 0.0, 0.4]", "t = 0.0, position = [0.4, 0.0, 0.4]",
     "task.waypoints[0].t", "> 0.0"),
    ("{ t = 1.0, position = [0.4, 0.1, 0.4] }", "{ t = 2.0, position = [0.4, 0.1, 0.4] }",
     "task.waypoints[1].t", "<= 1.0"),
    ("position = [0.4, 0.1, 0.4]", "position = [0.4, 0.1]", "task.waypoints[1].position", "array of 3"),
    ("position = [0.4, 0.1, 0.4]", "position = [0.4, 0.1, inf]", "task.waypoints[1].position[2]", "finite"),
    ("position = [0.4, 0.1, 0.4] }", "position = [0.4, 0.1, 0.4], speed = 2 }", "task.waypoints[1].speed", "unknown key"),
    ("radius = 0.1", "radius = 0.0", "head.radius", ">= 0.001"),
    ("radius = 0.1", "radius = -0.2", "head.radius", ">= 0.001"),
    ("radius = 0.1", "radius = 0.1\ncontact_radius = 0.12", "head.contact_radius", "<= 0.1"),
    ("{ t = 0.0, position = [0.3, 0.5, 0.8] }", "{ t = 0.0, position = [0.3, 0.5, 0.8], rpy = [0, 0, 0] }",
     "head.waypoints[0].rpy", "unknown key"),
    ("q0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]", "q0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0]", "robot.q0", "array of 7"),
    (f'urdf = "{URDF}"', 'urdf = "missing.urdf"', "robot.urdf", "no such file"),
    ("nullspace_stiffness = 10.0", 'variant = "no_qp"', "controller.variant", "--variant"),
    ("nullspace_stiffness = 10.0", "nullspace_stiffness = nan", "controller.nullspace_stiffness", "finite"),
    ('[scenario]\nname = "tiny"\nduration = 1.0\nseed = 3\n', "scenario = 3\n", "scenario", "must be a table"),
    (BASE[BASE.index("[task]"):BASE.index("[head]")], "[task]\nwaypoints = 3\n", "task.waypoints",
     "must be an array of tables"),
    ("waypoints = [ { t = 0.0, position = [0.3, 0.5, 0.8] }, { t = 1.0, position = [0.3, 0.4, 0.8] } ]",
     "waypoints = []", "head.waypoints", "must be a non-empty array"),
    ("[controller]", '[scene]\nboxes = [{ name = "head", position = [0, 0, 0], size = [1, 1, 1] }]\n[controller]',
     "scene.boxes[0].name", "taken"),
    ("[controller]", '[expect]\nh_min = 0\n[controller]', "expect.h_min", "must be a string"),
]


@pytest.mark.parametrize(("old", "new", "key", "words"), CASES, ids=[c[2] + ":" + c[3] for c in CASES])
def test_bad_values_name_file_and_key(tmp_path: Path, old: str, new: str, key: str, words: str) -> None:
    path = write(tmp_path, edit(old, new))
    with pytest.raises(ScenarioError) as err:
        scn.load(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: {key}: "), msg
    assert words in msg, msg


def test_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("seed = 3", "seed = = 3"))
    with pytest.raises(ScenarioError, match=rf"^{path}: not valid TOML: .*line 4"):
        scn.load(path)


def test_missing_file() -> None:
    with pytest.raises(ScenarioError, match=r"^nowhere\.toml: cannot read"):
        scn.load("nowhere.toml")


def test_q0_outside_limits_names_the_joint(tmp_path: Path, model) -> None:
    path = write(tmp_path, edit("-2.2, 0.0, 2.0", "-0.01, 0.0, 2.0"))  # joint 4 limit is -0.0698
    sc = scn.load(path)
    with pytest.raises(ScenarioError) as err:
        scn.load_model(sc)
    msg = str(err.value)
    assert msg.startswith(f"{path}: robot.q0[3]: -0.01 is outside the limits of panda_joint4"), msg


def test_unknown_tip_is_a_scenario_error(tmp_path: Path) -> None:
    sc = scn.load(write(tmp_path, edit('tip = "panda_hand_tcp"', 'tip = "panda_nose"')))
    with pytest.raises(ScenarioError, match=rf"^{tmp_path}/s.toml: robot.tip: .*panda_nose"):
        scn.load_model(sc)


def test_controller_settings_are_validated_natively(tmp_path: Path) -> None:
    sc = scn.load(write(tmp_path, edit("nullspace_stiffness = 10.0", "nullspace_stiffness = -1.0")))
    model = scn.load_model(sc)
    with pytest.raises(ScenarioError, match=rf"^{tmp_path}/s.toml: controller.nullspace_stiffness: "):
        scn.make_controller(sc, model, "ns_qp")
    sc = scn.load(write(tmp_path, edit("nullspace_stiffness = 10.0", "nullspace_stifness = 1.0")))
    with pytest.raises(ScenarioError, match=rf"^{tmp_path}/s.toml: controller.*nullspace_stifness"):
        scn.make_controller(sc, model, "ns_qp")


def test_head_trajectory_matches_waypoints(tmp_path: Path) -> None:
    from nscbf.runner import head_trajectory

    sc = scn.load(write(tmp_path, BASE))
    ref = head_trajectory(sc).sample(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(ref.position[[0, 2]], [[0.3, 0.5, 0.8], [0.3, 0.4, 0.8]])
    np.testing.assert_allclose(ref.position[1], [0.3, 0.45, 0.8])  # min-jerk midpoint is the midpoint


def test_broken_urdf_is_a_scenario_error(tmp_path: Path) -> None:
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link name='a'/>")  # truncated XML
    sc = scn.load(write(tmp_path, edit(f'urdf = "{URDF}"', 'urdf = "broken.urdf"')))
    with pytest.raises(ScenarioError, match=rf"^{tmp_path}/s.toml: robot.urdf: "):
        scn.load_model(sc)


def test_plant_reflex_is_checked(tmp_path: Path) -> None:
    sc = scn.load(write(tmp_path, BASE.replace("[controller]", '[plant]\nreflex = "stop"\n\n[controller]')))
    assert sc.plant.reflex == "stop"
    assert scn.load(write(tmp_path, BASE)).plant.reflex == "log"
    with pytest.raises(ScenarioError, match=r"plant\.reflex: must be one of log, stop"):
        scn.load(write(tmp_path, BASE.replace("[controller]", '[plant]\nreflex = "halt"\n\n[controller]')))
    with pytest.raises(ScenarioError, match=r"plant\.brake: unknown key"):
        scn.load(write(tmp_path, BASE.replace("[controller]", '[plant]\nbrake = 1\n\n[controller]')))
