"""Shared fixtures: the repository's paths and the loaded Panda model."""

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
