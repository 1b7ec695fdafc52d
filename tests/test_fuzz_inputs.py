"""Fuzzing with hypothesis: scenario parsing and the Python API on arbitrary input. Whatever the input,
the answer is a result or the promised error (ScenarioError naming the file and a key; TypeError or
ValueError naming the argument), never another exception, and nothing non-finite comes back. The short
run is part of `make test` (profile "ci", deterministic); `make fuzz` runs profile "fuzz" (conftest.py).
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import nscbf
from nscbf import runner, scenario
from nscbf.errors import ScenarioError

from conftest import REPO, URDF

BASE_TEXT = (REPO / "tests" / "bad_inputs" / "base.toml").read_text().replace(
    'urdf = "../../models/panda.urdf"', f'urdf = "{URDF}"')
BASE = tomllib.loads(BASE_TEXT)

#: what a TOML value can be, including what the schema never wants
scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-20, max_value=20),
    st.integers(min_value=-2**63, max_value=2**63 - 1),
    st.integers(min_value=-5, max_value=20000),
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(["panda_link0", "panda_link1", "panda_hand_tcp", "world", "table", "panda_link4_capsule",
                     "ns_qp", "../x"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=8),
                                                       st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                      max_leaves=12)


def key_paths(doc, prefix=()):
    """Every path of keys and list indices in the document."""
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append((*prefix, k))
            out.extend(key_paths(v, (*prefix, k)))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append((*prefix, i))
            out.extend(key_paths(v, (*prefix, i)))
    return out


PATHS = key_paths(BASE) + [("controller", "max_obstacles"), ("controller", "nullspace_stiffness"),
                           ("controller", "safety", "a_br"), ("scenario", "control_rate_hz"),
                           ("head", "contact_radius"), ("robot", "tip")]


def mutate(doc, path, value, delete: bool):
    node = doc
    for k in path[:-1]:
        if isinstance(node, dict):
            node = node.setdefault(k, {})
        elif isinstance(node, list) and isinstance(k, int) and k < len(node):
            node = node[k]
        else:
            return
    last = path[-1]
    if isinstance(node, dict):
        if delete:
            node.pop(last, None)
        else:
            node[last] = value
    elif isinstance(node, list) and isinstance(last, int) and last < len(node):
        if delete:
            del node[last]
        else:
            node[last] = value


edits = st.lists(st.tuples(st.sampled_from(PATHS), values, st.booleans()), min_size=1, max_size=4)


def check_loaded(sc: scenario.Scenario) -> None:
    """A scenario that loads either passes the shared validation or is refused with a ScenarioError; one
    that passes and is short runs without raising and without non-finite torque."""
    try:
        runner.episode_parts(sc, "ns_qp")
    except ScenarioError as e:
        assert str(e).startswith(f"{sc.path}: "), e
        return
    if sc.steps <= 100:
        res = runner.run_episode(sc, "ns_qp", None, progress=False, record=False)
        assert np.all(np.isfinite(res.series["tau"]))


@given(edits=edits)
def test_mutated_scenarios_load_or_name_the_key(tmp_path_factory, edits) -> None:
    doc = copy.deepcopy(BASE)
    for path, value, delete in edits:
        mutate(doc, path, value, delete)
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):  # not representable in TOML (e.g. a heterogeneous array)
        assume(False)
    path = tmp_path_factory.mktemp("fuzz") / "case.toml"
    path.write_text(text)
    try:
        sc = scenario.load(path)
    except ScenarioError as e:
        assert str(e).startswith(f"{path}: "), e
        return
    check_loaded(sc)


@given(text=st.text(max_size=400))
def test_arbitrary_text_is_a_scenario_error(tmp_path_factory, text) -> None:
    path = tmp_path_factory.mktemp("fuzz") / "case.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=f"^{path}: "):
        scenario.load(path)


# ---- the Python API --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def api():
    model = nscbf.RobotModel.from_urdf(str(URDF), tip="panda_hand_tcp")
    return model, nscbf.Controller(model, {})


def any_array(max_dims: int = 3):
    """Arrays of any dtype, dimensionality and values, plus non-arrays."""
    dtypes = st.sampled_from([np.float64, np.float32, np.int64, np.bool_, np.complex128])
    arrays = hnp.arrays(dtypes, hnp.array_shapes(min_dims=0, max_dims=max_dims, max_side=8))
    good = hnp.arrays(np.float64, st.sampled_from([(7,), (3,), (4,), (1, 7), (2, 7), (0, 7), (4, 4)]),
                      elements=st.floats(allow_nan=True, allow_infinity=True, width=64))
    return st.one_of(good, good, arrays, st.lists(st.floats(), max_size=8), st.none(), st.text(max_size=4))


def assert_named(error: Exception, names: tuple[str, ...]) -> None:
    assert isinstance(error, (TypeError, ValueError)), repr(error)
    assert str(error).startswith(names), str(error)


def finite(result) -> bool:
    return all(np.all(np.isfinite(np.asarray(r, dtype=float))) for r in (result if isinstance(result, tuple) else (result,)))


MODEL_CALLS = {
    "pose": (lambda m, q, x: m.pose(q), ("q",)),
    "jacobian": (lambda m, q, x: m.jacobian(q), ("q",)),
    "mass_matrix": (lambda m, q, x: m.mass_matrix(q), ("q",)),
    "coriolis_matrix": (lambda m, q, x: m.coriolis_matrix(q, x), ("q", "qd")),
    "point_jacobian": (lambda m, q, x: m.point_jacobian(q, "panda_link4", x), ("q", "point")),
    "point_jdot_qd": (lambda m, q, x: m.point_jdot_qd(q, q, "panda_link5", x), ("q", "qd", "point")),
}


@given(call=st.sampled_from(sorted(MODEL_CALLS)), q=any_array(), x=any_array())
def test_model_calls_on_arbitrary_arrays(api, call, q, x) -> None:
    model, _ = api
    fn, names = MODEL_CALLS[call]
    try:
        result = fn(model, q, x)
    except Exception as e:  # noqa: BLE001 - the property is which exceptions
        assert_named(e, names)
        return
    assert finite(result)


@given(q=any_array(), qd=any_array(), pos=any_array(), quat=any_array(), obstacles=any_array(),
       t=st.floats(allow_nan=True, allow_infinity=True))
def test_controller_step_on_arbitrary_arrays(api, q, qd, pos, quat, obstacles, t) -> None:
    model, controller = api
    controller.reset(np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]))
    try:
        tau = controller.step(t, q, qd, pos, quat, np.zeros(3), np.zeros(3), obstacles)
    except Exception as e:  # noqa: BLE001
        assert_named(e, ("t", "q", "qd", "ref_position", "ref_quat", "obstacles"))
        return
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= np.asarray(model.tau_max))


@given(settings=st.dictionaries(
    st.sampled_from(["nullspace_stiffness", "nullspace_damping", "max_obstacles", "torque_limit_scale",
                     "torque_rate_limit", "cartesian_stiffness", "safety", "q_desired", "variant", "bogus"]),
    values, max_size=4))
def test_controller_settings_are_accepted_or_name_the_key(api, settings) -> None:
    model, _ = api
    try:
        c = nscbf.Controller(model, settings)
    except ValueError as e:
        assert str(e).startswith("controller"), str(e)
        return
    # accepted settings round-trip through the recorded form
    assert nscbf.Controller(model, c.settings()).settings() == c.settings()
    assert all(math.isfinite(v) for v in (c.settings()["nullspace_stiffness"], c.settings()["torque_rate_limit"]))
