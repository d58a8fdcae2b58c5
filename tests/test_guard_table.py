"""launch/guard_table.py reads the restores back from the runner's own log lines."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "launch"))

import guard_table  # noqa: E402

from pbt.trainer import restore_message  # noqa: E402

# two lines made by the trainer's own formatter (pbt/trainer.py `restore_message`, what
# PolicyTrainer logs at a restore), between other output
LOG = ("[0:01:00] steps 1,000 | updates member0 500\n"
       f"member0: {restore_message(550, False, 0.75, 6.4, 100, 1, 0.5, 200)}\n"
       f"member1: {restore_message(3177, True, -0.38, 6.4, 77, 8, 4.914e-05, 200)}\n"
       "eval: eval/sp/member0 7.62\n")


def test_parse_restores_reads_sp_weight_and_final_check():
    events = guard_table.parse_restores(LOG, alpha_cut=0.1)
    assert [e["sp"] for e in events] == [0.75, -0.38]
    assert [e["final"] for e in events] == [0.0, 1.0]
    # the weight before a restore is the alpha after it over the cut
    assert abs(events[0]["weight"] - 5.0) < 1e-12 and abs(events[1]["weight"] - 4.914e-04) < 1e-15
    assert guard_table.parse_restores("no restores here\n", alpha_cut=0.5) == []


def test_target_line_applies_both_targets_by_hand():
    g = [{"alpha": 1.0, "sp": [6.5, 7.0], "jsd": 0.04}, {"alpha": 1.0, "sp": [7.2, 6.4], "jsd": 0.06}]
    # floor 0.9 x 7.0 = 6.3 <= 6.4; mean JSD 0.05 = 2.5 x 0.02, SE std([0.04, 0.06]) / sqrt 2 = 0.01
    line = guard_table.target_line(g, "sp", "jsd", base_sp=7.0, base_jsd=0.02)
    assert "lowest member SP 6.40 -> met" in line
    assert "mean JSD 0.050 +- 0.010 = 2.50x the baseline -> met (1.0 SE from 2x)" in line
    line = guard_table.target_line(g, "sp", "jsd", base_sp=7.2, base_jsd=0.03)  # floor 6.48 > 6.4
    assert "6.40 -> NOT met" in line and "1.67x the baseline -> NOT met" in line


def test_paired_line_pairs_runs_by_seed():
    base = [{"seed": 0, "jsd": 0.02}, {"seed": 1, "jsd": 0.25}, {"seed": 2, "jsd": 0.01}]
    g = [{"seed": 0, "jsd": 0.08}, {"seed": 1, "jsd": 0.13}, {"seed": 9, "jsd": 0.5}]
    # seeds 0 and 1 pair: +0.06 and -0.12, mean -0.03, SE std(ddof 1) / sqrt 2 = 0.09; seed 9 has no pair
    assert guard_table.paired_line(g, base, "jsd") == (
        "paired by seed: JSD minus the same seed's alpha-0 JSD -0.030 +- 0.090 over 2 seeds, above 0 in 1")
    assert guard_table.paired_line([{"seed": 5, "jsd": 0.1}], base, "jsd") is None


def test_study_member_sp_reads_cpu_studys_members_evaluation(tmp_path):
    import json
    run = tmp_path / "trajedi_s0"
    assert guard_table.study_member_sp(run) is None
    out = tmp_path / "eval_members" / "trajedi_s0"
    out.mkdir(parents=True)
    agents = [{"policy_id": 1, "role": "member", "sp": {"mean": 2.5}},
              {"policy_id": 0, "role": "member", "sp": {"mean": 2.4}}]
    (out / "results.json").write_text(json.dumps({"methods": {"trajedi_s0": {"agents": agents}}}))
    assert guard_table.study_member_sp(run) == [2.4, 2.5]  # in policy order
