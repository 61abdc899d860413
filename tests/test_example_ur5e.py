"""The UR5e example end to end: examples/ur5e_pick_place.script (a PolyScope e-Series export)
with its config (examples/ur5e_pick_place.script.toml: [robot] model = "ur5e", a gripper, the
cupboard scene) is optimized, and its two joint moves past the cupboard are planned
collision-free for the UR5e's own kinematics and link geometry."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from spidp.testing import run_cli

pytestmark = pytest.mark.slow     # the UR5e export optimized end to end

EXAMPLES = Path(__file__).parents[1] / "examples"

def test_ur5e_export_is_optimized_and_planned_for_the_ur5e(tmp_path: Path) -> None:
    for name in ("ur5e_pick_place.script", "ur5e_pick_place.script.toml"):
        shutil.copy(EXAMPLES / name, tmp_path / name)
    (tmp_path / "scenes").symlink_to(EXAMPLES / "scenes")
    out, report = tmp_path / "out.script", tmp_path / "report.json"
    result = run_cli([str(tmp_path / "ur5e_pick_place.script"), "--config", str(tmp_path / "ur5e_pick_place.script.toml"),
                      "--iterations", "2", "--no-progress", "-o", str(out), "--report", str(report)])
    assert result.exit_code == 0, result.stderr
    data = json.loads(report.read_text())
    assert data["robot"]["model"] == "ur5e" and data["robot"]["named"]
    assert data["status"] == "ok" and data["objective"]["after"] <= data["objective"]["before"]
    planned = data["planned_motions"]
    assert len(planned) == 2 and all(m["collision_free"] for m in planned)
    assert not any("default arm is a CB3 UR5" in n for n in data["notes"])
    text = out.read_text()
    assert text.count("# >>> spidp:plan:movej[3]") == 1 and text.count("# >>> spidp:plan:movej[4]") == 1
    assert "set_target_payload(1.250000" in text and '$ 13 "Pre_place" "breakAfter"' in text
