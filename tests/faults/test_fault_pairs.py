"""A representative subset of the fault-combination matrix (bench/fault_matrix.py runs every pair at
several points): each pair, overlapping, on real processes; the run ends completed with every frame
recorded exactly once and the rig safe."""

from __future__ import annotations

import pytest

PAIRS = [
    ("host_disk_full", "kill_recorder"),  # the recorder dies while its disk is full
    ("link_cut", "sigterm_agent"),  # the agent is restarted while the host is cut off
    ("kill_recorder", "kill_agent"),  # both sides lose power
    ("clock_jump", "kill_agent"),  # the wall clock steps an hour, then a power cut
]


@pytest.mark.slow
@pytest.mark.parametrize("pair", PAIRS, ids=["+".join(p) for p in PAIRS])
def test_fault_pair_ends_completed_with_every_frame_once(scenario, pair):
    outcome = scenario(pair, point=3).run(timeout=120)
    assert outcome.ok, outcome
    assert outcome.recorded == outcome.expected and outcome.duplicated == 0
