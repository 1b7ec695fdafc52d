"""Bad URDFs and bad arguments give the promised errors: ModelError naming the file and the link or
joint; ValueError naming the argument (wrong shape, NaN, inf) or the unknown frame."""

import re

import numpy as np
import pytest

import nscbf


def joint_block(text: str, joint: str) -> str:
    m = re.search(rf'<joint name="{joint}".*?</joint>', text, re.S)
    assert m, joint
    return m.group(0)


def link_block(text: str, link: str) -> str:
    m = re.search(rf'<link name="{link}">.*?</link>', text, re.S)
    assert m, link
    return m.group(0)


def edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def without_inertial(t):
    block = link_block(t, "panda_link4")
    return edit(t, block, re.sub(r"<inertial>.*?</inertial>", "", block, flags=re.S))


def without_limit(t):
    block = joint_block(t, "panda_joint3")
    return edit(t, block, re.sub(r"<limit[^>]*/>", "", block))


def incomplete_limit(t):
    block = joint_block(t, "panda_joint2")
    return edit(t, block, re.sub(r' velocity="[^"]*"', "", block))


def without_axis(t):
    block = joint_block(t, "panda_joint6")
    return edit(t, block, re.sub(r"<axis[^>]*/>", "", block))


def duplicate_link(t):
    return edit(t, '<link name="panda_hand_tcp">', '<link name="panda_link2">')


def duplicate_joint(t):
    return edit(t, '<joint name="panda_joint5"', '<joint name="panda_joint4"')


def branching(t):
    extra = ('<link name="camera_link"/><joint name="camera_joint" type="fixed">'
             '<parent link="panda_link6"/><child link="camera_link"/></joint></robot>')
    return edit(t, "</robot>", extra)


def disconnected(t):
    return edit(t, "</robot>", '<link name="loose_link"/></robot>')


def prismatic(t):
    block = joint_block(t, "panda_joint7")
    return edit(t, block, block.replace('type="revolute"', 'type="prismatic"'))


CASES = [
    (without_inertial, "panda_link4", "inertial"),
    (without_limit, "panda_joint3", "limit"),
    (incomplete_limit, "panda_joint2", "velocity"),
    (without_axis, "panda_joint6", "axis"),
    (duplicate_link, "panda_link2", "two link"),
    (duplicate_joint, "panda_joint4", "two joint"),
    (branching, "panda_link6", "branches"),
    (disconnected, "loose_link", "not connected"),
    (prismatic, "panda_joint7", "prismatic"),
]


@pytest.mark.parametrize("make,name,what", CASES, ids=[c[0].__name__ for c in CASES])
def test_bad_urdf_raises_model_error_naming_file_and_element(tmp_path, urdf_path, make, name, what):
    bad = tmp_path / f"{make.__name__}.urdf"
    bad.write_text(make(urdf_path.read_text()))
    with pytest.raises(nscbf.ModelError) as err:
        nscbf.RobotModel.from_urdf(str(bad))
    msg = str(err.value)
    assert str(bad) in msg and f"'{name}'" in msg and what in msg, msg


def test_unknown_tip_is_a_model_error_listing_the_frames(urdf_path):
    with pytest.raises(nscbf.ModelError) as err:
        nscbf.RobotModel.from_urdf(str(urdf_path), tip="panda_flange")
    msg = str(err.value)
    assert str(urdf_path) in msg and "'panda_flange'" in msg and "panda_hand_tcp" in msg, msg


def test_missing_file_is_a_model_error_naming_it(tmp_path):
    with pytest.raises(nscbf.ModelError, match="nope.urdf"):
        nscbf.RobotModel.from_urdf(str(tmp_path / "nope.urdf"))


def test_model_error_is_a_value_error():
    assert issubclass(nscbf.ModelError, ValueError)


Q = np.zeros(7)
P = np.zeros(3)
CALLS = {
    "q": lambda m, q: m.pose(q),
    "q ": lambda m, q: m.mass_matrix(q),
    "qd": lambda m, qd: m.coriolis_matrix(Q, qd),
    "qd ": lambda m, qd: m.jdot_qd(Q, qd),
    "point": lambda m, p: m.point_jacobian(Q, "panda_link5", p),
    "point ": lambda m, p: m.point_jdot_qd(Q, Q, "panda_link5", p),
}


@pytest.mark.parametrize("arg", list(CALLS))
@pytest.mark.parametrize("kind", ["shape", "nan", "inf"])
def test_bad_arguments_raise_value_error_naming_the_argument(model, arg, kind):
    n = 3 if arg.startswith("point") else 7
    value = {"shape": np.zeros(n + 1), "nan": np.full(n, np.nan), "inf": np.r_[np.zeros(n - 1), -np.inf]}[kind]
    with pytest.raises(ValueError, match=rf"^{arg.strip()}:"):
        CALLS[arg](model, value)


def test_unknown_frame_raises_value_error_listing_the_frames(model):
    for call in (lambda: model.frame_pose(Q, "flange"), lambda: model.frame_jacobian(Q, "flange"),
                 lambda: model.point_jacobian(Q, "flange", P)):
        with pytest.raises(ValueError, match=r"'flange'.*panda_link0.*panda_hand_tcp"):
            call()


def test_properties_and_capsules(model):
    assert model.tip == "panda_link8"
    assert model.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    assert np.allclose(model.q_mid, (model.q_min + model.q_max) / 2)
    assert np.array_equal(model.tau_max, [87, 87, 87, 87, 12, 12, 12])
    caps = model.capsules()
    assert [c["link"] for c in caps] == [f"panda_link{i}" for i in range(1, 8)] + ["panda_hand"]
    assert all(c["radius"] > 0 and c["a"].shape == (3,) for c in caps)
