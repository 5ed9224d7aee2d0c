"""station.bench_planning on a scenario of every object family, not only cylinders."""

import re

from station.bench_planning import main


def test_plans_picks_of_any_object_family(capsys):
    assert main(["scenarios/household.yaml", "--points", "2"]) == 0
    out = capsys.readouterr().out
    planned = re.search(r"picks planned \(.*? of (\d+)\) \| (\d+) / (\d+) \|", out)
    assert planned, out
    objects, done, offered = map(int, planned.groups())
    assert objects == 14
    assert 0 < done <= offered <= objects
    assert "| lift path (10 IK samples) |" in out
