"""launch/guard_table.py reads the restores back from the runner's own log lines."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "launch"))

import guard_table  # noqa: E402

# two lines as PolicyTrainer writes them (pbt/trainer.py `_guard_check`), between other output
LOG = """[0:01:00] steps 1,000 | updates member0 500
member0: guard: restored the last good snapshot at update 550 (greedy SP 0.75 < floor 6.40; 100 updates undone; restore 1, alpha now 0.5, ramped in over 200 updates)
member1: guard: restored the last good snapshot at update 3177 (final check) (greedy SP -0.38 < floor 6.40; 77 updates undone; restore 8, alpha now 4.914e-05, ramped in over 200 updates)
eval: eval/sp/member0 7.62
"""


def test_parse_restores_reads_sp_weight_and_final_check():
    events = guard_table.parse_restores(LOG, alpha_cut=0.1)
    assert [e["sp"] for e in events] == [0.75, -0.38]
    assert [e["final"] for e in events] == [0.0, 1.0]
    # the weight before a restore is the alpha after it over the cut
    assert abs(events[0]["weight"] - 5.0) < 1e-12 and abs(events[1]["weight"] - 4.914e-04) < 1e-15
    assert guard_table.parse_restores("no restores here\n", alpha_cut=0.5) == []
