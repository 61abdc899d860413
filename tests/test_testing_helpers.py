"""The golden-test helpers that plugin authors use for their own skills."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from spidp.skills.contact import Insert, SpiralSearch
from spidp.skills.motion import MoveL
from spidp.testing import assert_skill_golden, pose, skill_record

GOLDEN = Path(__file__).parent / "golden" / "skills"


@pytest.mark.parametrize("case, skill, args", [
    ("movel.json", MoveL(), {"pose": pose(-0.40, -0.15, 0.30, 0.0, 3.1416, 0.0), "a": 1.2, "v": 0.25}),
    ("spiral_search.json", SpiralSearch(), {"spiral_extents": [0.006, 0.006], "contact_force": 12.0,
                                            "pitch": 0.001, "speed": 0.01}),
    ("insert.json", Insert(), {"depth": 0.02, "pushing_force": 20.0, "speed": 0.01}),
])
def test_builtin_skills_match_their_golden_records(case, skill, args, golden) -> None:
    golden(GOLDEN, skill_record(skill, args), case)


def test_skill_record_is_stable_and_meaningful() -> None:
    args = {"pose": pose(-0.40, -0.15, 0.30, 0.0, 3.1416, 0.0), "a": 1.2, "v": 0.25}
    first, second = skill_record(MoveL(), args), skill_record(MoveL(), args)
    assert first == second
    record = json.loads(first)
    assert record["tcp_xyz"][-1] == pytest.approx([-0.40, -0.15, 0.30], abs=1e-6)
    assert record["duration_s"] > 0 and record["success"] == 1.0


def test_a_changed_prediction_fails_the_golden_comparison(tmp_path) -> None:
    path = tmp_path / "movel.json"
    args = {"pose": pose(-0.40, -0.15, 0.30, 0.0, 3.1416, 0.0), "a": 1.2, "v": 0.25}
    assert assert_skill_golden(path, MoveL(), args, update=True)
    with pytest.raises(AssertionError, match="differs"):
        assert_skill_golden(path, MoveL(), {**args, "v": 0.5}, update=False)
