"""Contact severity: each contact event between a body part and a link, its relative speed, and the
ISO/TS 15066 permissible transient contact speed for the part's body region.

The limits come from ISO/TS 15066:2016 Annex A: the maximum permissible quasi-static force F_QS per
body region (Table A.2), the effective spring constant K and the effective mass m_H of the region
(Table A.3). A transient contact may reach F_T = 2 F_QS (Table A.2, the transient factor of at least 2).
The permissible speed follows from the energy balance of A.3 (docs/people.md repeats the derivation):

    v_max = F_T / sqrt(mu k),  mu = (1/m_H + 1/m_R)^-1,  m_R = M/2 + m_L

M the mass of the robot's moving parts and m_L the payload (from the plant: the limits shrink with the
payload a scenario adds). The skull, forehead and face have no transient limit: the standard gives
none because such contact is to be avoided, so every such contact counts as forbidden
(`contacts_forbidden`), whatever its speed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from nscbf.metrics import intervals

#: region: (F_QS in N, Table A.2; K in N/mm and m_H in kg, Table A.3; transient contact permitted)
ISO_TS_15066: dict[str, tuple[float, float, float, bool]] = {
    "skull": (130.0, 150.0, 4.4, False),
    "face": (65.0, 75.0, 4.4, False),
    "neck": (150.0, 50.0, 1.2, True),
    "back": (210.0, 35.0, 40.0, True),
    "chest": (140.0, 25.0, 40.0, True),
    "abdomen": (110.0, 10.0, 40.0, True),
    "pelvis": (180.0, 25.0, 40.0, True),
    "upper_arm": (150.0, 30.0, 3.0, True),
    "lower_arm": (160.0, 40.0, 2.0, True),
    "hand": (140.0, 75.0, 0.6, True),
    "thigh": (220.0, 50.0, 75.0, True),
    "lower_leg": (130.0, 60.0, 75.0, True),
}
TRANSIENT_FACTOR = 2.0


def speed_limit(region: str, robot_mass_kg: float, payload_kg: float = 0.0) -> float | None:
    """Permissible transient contact speed (m/s) for the region, None where the standard allows none.
    robot_mass_kg: M, the robot's moving parts without the payload; payload_kg: m_L."""
    f_qs, k_n_mm, m_h, transient = ISO_TS_15066[region]
    if not transient:
        return None
    m_r = robot_mass_kg / 2 + payload_kg
    mu = 1.0 / (1.0 / m_h + 1.0 / m_r)
    return TRANSIENT_FACTOR * f_qs / math.sqrt(mu * k_n_mm * 1000.0)


def contact_list(series: dict[str, np.ndarray], parts: list[str], regions: list[str], links: list[str],
                 dt: float, robot_mass_kg: float, payload_kg: float = 0.0) -> list[dict[str, Any]]:
    """One entry per contact event (a run of ticks with contact between one part and one link): when,
    which part (its region) and link, the relative speed of the closest points at impact (the larger of
    the tick before the contact and its first tick), its normal part, the region's limit and the ratio."""
    pairs = np.asarray(series["contact_pairs"]) > 0  # (N, P, L)
    t = np.asarray(series["t"])
    t_end = float(t[-1] + dt) if t.size else 0.0
    out: list[dict[str, Any]] = []
    for j, link in np.argwhere(pairs.any(axis=0)):
        for start, end in intervals(pairs[:, j, link], t, t_end):
            k = int(round(start / dt))
            window = slice(max(k - 1, 0), k + 1)
            speed = float(series["rel_speed"][window, j, link].max())
            approach = float(max(0.0, -series["closing"][window, j, link].min()))
            limit = speed_limit(regions[j], robot_mass_kg, payload_kg)
            out.append({"t_start": start, "t_end": end, "part": parts[j], "region": regions[j], "link": links[link],
                        "speed_m_s": speed, "approach_speed_m_s": approach, "limit_m_s": limit,
                        "speed_ratio": speed / limit if limit is not None else None})
    return sorted(out, key=lambda e: (e["t_start"], e["part"], e["link"]))


def contact_summary(events: list[dict[str, Any]]) -> dict[str, Any]:
    """Gateable numbers: the largest contact speed, the largest speed / ISO limit (0 without contact),
    and how many contacts hit a region where the standard permits none."""
    ratios = [e["speed_ratio"] for e in events if e["speed_ratio"] is not None]
    return {"contact_speed_max_m_s": max((e["speed_m_s"] for e in events), default=0.0),
            "contact_speed_ratio_max": max(ratios, default=0.0),
            "contacts_forbidden": sum(1 for e in events if e["limit_m_s"] is None)}


def limits_table(robot_mass_kg: float, payload_kg: float = 0.0) -> str:
    """The markdown table of docs/people.md (`python -m nscbf.severity` prints it; a test compares)."""
    lines = ["| region | F_QS (N) | K (N/mm) | m_H (kg) | v_max (m/s), no payload |", "|---|---|---|---|---|"]
    for region, (f_qs, k, m_h, _) in ISO_TS_15066.items():
        v = speed_limit(region, robot_mass_kg, payload_kg)
        shown = "none: contact is forbidden" if v is None else f"{v:.2f}"
        lines.append(f"| {region} | {f_qs:g} | {k:g} | {m_h:g} | {shown} |")
    return "\n".join(lines)


def main() -> int:
    from pathlib import Path

    from nscbf.plant import Plant

    urdf = Path(__file__).resolve().parents[2] / "models" / "panda.urdf"
    mass = Plant(urdf, 0.1, tip="panda_hand_tcp").moving_mass()
    print(f"robot moving mass M = {mass:.2f} kg ({urdf.name})\n")
    print(limits_table(mass))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
