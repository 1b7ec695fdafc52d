"""nscbf.soundness: the issue-8 criteria from a campaign folder, on a hand-made results table."""

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from nscbf.soundness import AGAINST_FIRST, criteria, main, table


def row(index: int, variant: str, **kw) -> dict:
    base = {"index": index, "variant": variant, "error": None, "h_min": 0.1, "d_min_m": 0.3, "contacts": 0,
            "qd_limit_ratio_max": 0.5, "tip_speed_max_m_s": 0.2, "k_n_final_ratio": 1.0, "d_n_final_ratio": 1.0,
            "qp_infeasible_ticks": 0, "main_task_deviation_m": 0.0, "main_task_deviation_rad": 0.0,
            "stiffness_release_t": None, "duration_s": 7.0, "stiffness_restore_s": None, "main_task_flag": None,
            "q_limit_violation_ticks": 0, "tip_angular_speed_max_rad_s": 0.1, "task_error_final_m": 0.0}
    return {**base, **kw}


def test_criteria_count_pairs_contacts_and_restoration(tmp_path: Path) -> None:
    rows = [
        row(0, "no_qp"), row(0, "ns_qp", h_min=0.05, d_min_m=0.29),  # worse on both -> counted
        row(1, "no_qp", contacts=5, qd_limit_ratio_max=2.0, q_limit_violation_ticks=3, tip_angular_speed_max_rad_s=3.0),
        row(1, "ns_qp", contacts=5, qd_limit_ratio_max=1.5, main_task_deviation_m=0.01, main_task_flag="contact",
            task_error_final_m=0.2),
        row(2, "no_qp"), row(2, "ns_qp", stiffness_release_t=2.0, stiffness_restore_s=3.0, k_n_final_ratio=0.5,
                             q_limit_violation_ticks=1),
        row(3, "no_qp"), row(3, "ns_qp", stiffness_release_t=2.0, stiffness_restore_s=0.5, main_task_deviation_m=0.003),
        row(4, "no_qp", error="boom"), row(4, "ns_qp"),  # not a pair
        row(5, "no_qp"), row(5, "ns_qp", stiffness_release_t=6.5, k_n_final_ratio=0.2),  # the head never left
    ]
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "results.parquet")
    c = criteria(tmp_path)
    assert c["episodes (pairs ns_qp, no_qp)"] == "5"
    assert c["ns_qp worse than no_qp (h_min by > 0.01 and D_min by > 2 mm)"].startswith("1 / 5")
    assert c["ns_qp worse than no_qp, episodes without contact"].startswith("1 / 4")
    assert c["  of which h_min >= 0 in both runs"] == "1"  # 0.05 against 0.1
    assert c["ns_qp: joint speed > qd_max"].startswith("1 / 5")
    assert c["ns_qp: joint speed > qd_max, episodes without contact"].startswith("0 / 4")
    assert c["no_qp: joint speed > qd_max, episodes without contact"].startswith("0 / 4")
    assert c["ns_qp: k, d restored at the end"].startswith("3 / 5")
    assert c["ns_qp: restored within 2 s, episodes where no row demands during the last 2 s"].startswith("1 / 2")
    assert c["ns_qp: deviation <= 2 mm and 0.02 rad"].startswith("3 / 5")
    assert c["ns_qp: deviation > 5 mm"].startswith("1 / 5")
    assert c["ns_qp: deviation > 5 mm, episodes without contact"].startswith("0 / 4")
    assert c["  of which flagged, by cause"] == "contact: 1"
    assert c["no_qp: tip turning > 2.5 rad/s"].startswith("1 / 5")
    assert c["no_qp: tip turning > 2.5 rad/s, episodes without contact"].startswith("0 / 4")
    assert c["ns_qp: tip turning > 2.5 rad/s"].startswith("0 / 5")
    assert c["ns_qp: a joint beyond its position limit"].startswith("1 / 5")
    assert c["ns_qp: a joint beyond its position limit, episodes without contact"].startswith("1 / 4")
    assert c["no_qp: a joint beyond its position limit"].startswith("1 / 5")
    assert c["no_qp: a joint beyond its position limit, episodes without contact"].startswith("0 / 4")
    assert c["ns_qp: more than 5 cm off its task at the end, episodes with contact"].startswith("1 / 1")
    assert c["no_qp: more than 5 cm off its task at the end, episodes with contact"].startswith("0 / 1")


def test_cli_refuses_a_folder_without_results(tmp_path: Path, capsys) -> None:
    try:
        main([str(tmp_path)])
    except SystemExit as e:
        assert e.code == 2
    assert "no results.parquet" in capsys.readouterr().err


def test_each_column_against_the_first_counts_where_its_ns_qp_is_less_safe(tmp_path: Path) -> None:
    first, second = tmp_path / "first", tmp_path / "second"
    for d in (first, second):
        d.mkdir()
    pq.write_table(pa.Table.from_pylist([r for i in range(4) for r in (row(i, "no_qp"), row(i, "ns_qp"))]),
                   first / "results.parquet")
    pq.write_table(pa.Table.from_pylist([
        row(0, "no_qp"), row(0, "ns_qp", h_min=0.05),                   # h lower by 0.05: counted
        row(1, "no_qp"), row(1, "ns_qp", h_min=0.095, d_min_m=0.299),   # both within the margins: not
        row(2, "no_qp"), row(2, "ns_qp", d_min_m=0.29),                 # D_min lower by 10 mm: counted
        row(3, "no_qp"), row(3, "ns_qp", h_min=0.5, d_min_m=0.4),       # better: not
        row(7, "no_qp"), row(7, "ns_qp", h_min=-1.0),                   # not in the first: not compared
    ]), second / "results.parquet")
    lines = table([first, second], ["a", "b"]).splitlines()
    row_of = next(line for line in lines if line.startswith(f"| {AGAINST_FIRST} |"))
    assert row_of == f"| {AGAINST_FIRST} | – | 1 / 1 of 4 |"
