"""Shared fixtures: the repository's paths and the loaded Panda model."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
URDF = REPO / "models" / "panda.urdf"
SCENARIOS = REPO / "scenarios"


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def urdf_path() -> Path:
    return URDF


@pytest.fixture(scope="session")
def model():
    import nscbf

    return nscbf.RobotModel.from_urdf(str(URDF), tip="panda_link8")


# Hypothesis profiles for the fuzz tests (tests/test_fuzz_inputs.py): "ci" is the short run of `make test`
# (no example database, nothing written), "fuzz" the long run of `make fuzz` (HYPOTHESIS_PROFILE=fuzz;
# its database in .hypothesis/ replays what it found).
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile("ci", max_examples=40, deadline=None, database=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("fuzz", max_examples=2_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
