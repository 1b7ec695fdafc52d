"""The probes in scenarios/probes/: scenes that find where the defaults stop holding (docs/soundness.md,
"Scenes nobody wrote"). They are not shipped scenarios (each breaks one of `nscbf check`'s invariants in
some variant, as its file says); what does hold in them is asserted here, together with what makes each
probe a probe (otherwise a change that made it easy would pass it vacuously). A probe whose every
variant comes to hold every invariant becomes a shipped scenario (stress_fast_reference,
stress_limits_start)."""

from __future__ import annotations

from pathlib import Path

import pytest

from nscbf import runner
from nscbf import scenario as scn

PROBES = Path(__file__).resolve().parent.parent / "scenarios" / "probes"
QD_MAX_RATIO = 1.0
TIP_SPEED_MAX = 1.7  # m/s, the Panda's Cartesian limit

CASES = [("fast_reference_payload", "no_qp"), ("fast_reference_payload", "ns_qp")]


@pytest.mark.parametrize(("probe", "variant"), CASES, ids=[f"{p}-{v}" for p, v in CASES])
def test_the_guard_holds_joint_and_tip_speed_in_the_probe(probe: str, variant: str) -> None:
    res = runner.run_episode(scn.load(PROBES / f"{probe}.toml"), variant, None, progress=False,
                             record=False, keep_series=False)
    assert res.error is None, res.error
    m = res.metrics
    print(f"\n{probe} {variant}: qd/qd_max {m['qd_limit_ratio_max']:.3f}, tip {m['tip_speed_max_m_s']:.3f} m/s, "
          f"turning {m['tip_angular_speed_max_rad_s']:.3f} rad/s, task error max {m['task_error_max_m']:.3f} m")
    assert m["qd_limit_ratio_max"] <= QD_MAX_RATIO and m["qd_limit_violation_ticks"] == 0
    assert m["tip_speed_max_m_s"] <= TIP_SPEED_MAX and m["tip_speed_violation_ticks"] == 0
    assert m["q_limit_margin_min_rad"] >= 0.0 and m["q_limit_violation_ticks"] == 0
    assert m["contacts"] == 0
    # what makes it a probe: the guard had to act, and the task could not be followed
    assert m["speed_guard_ticks"] > 100
    assert m["task_error_max_m"] > 0.1
