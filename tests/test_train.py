"""Learned shadow skills: recordings from the executor, the residual model and ``spidp-train``."""
from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import pytest
import torch

from spidp.params.config import parse_config
from spidp.lang.diagnostics import ConfigError
from spidp.planner.lie import vec_to_pose
from spidp.planner.robot import Robot
from spidp.planner.scene import load_scene
from spidp.app.recordings import load_samples
from spidp.shadow.residual import ResidualModel, load_model, load_residuals, save_model
from spidp.executor.rtde import read_rtde_csv
from spidp.shadow.skill import RobotState, SkillContext, Statement
from spidp.skills.contact import Insert, SpiralSearch
from spidp.app.train import main, record_dataset, train

pytestmark = pytest.mark.slow     # recordings from the executor and training runs

ROOT = Path(__file__).resolve().parents[1]
# The TCP 1 cm above the 10 mm hole of the engine block, tool pointing down.
START_Q = [0.45574702334427797, -3.7936346658069313, 1.9831415210897474, 0.23969682114567942,
           -1.5707963252149097, -1.1150493034506186]
PROGRAM = """# Spiral search and insertion above the 10 mm hole of the engine block.
spiral_extents = [0.004, 0.004]
contact_force = 12.5
search_speed = 0.02
depth = 0.02
pushing_force = 20

SpiralSearch(spiral_extents, contact_force, pitch=0.001, speed=search_speed)
Insert(depth, pushing_force, speed=0.01)
"""
VARY = {"contact_force": (5.0, 30.0), "pushing_force": (8.0, 50.0)}


# The same search and insertion with the peg's tip 10 cm below the flange, for the recordings: both
# judges check every contact of the arm (with the flange at the search height the wrist would touch
# the block, and the shoulder-down branch of START_Q puts the forearm into table_front).
PEG_PROGRAM = "set_tcp(pose(0.0, 0.0, 0.10, 0.0, 0.0, 0.0))\n" + PROGRAM


def tip_above_hole() -> list[float]:
    """Joints with the peg tip (TCP 10 cm out) 1 cm above the 10 mm hole, pointing down."""
    robot = Robot.ur5(elbow_limit=math.pi).with_tcp(vec_to_pose(torch.tensor([0, 0, 0.10, 0, 0, 0.0], dtype=torch.float64)))
    pose = vec_to_pose(torch.tensor([0.35, 0.05, 0.13, 0.0, math.pi, 0.0], dtype=torch.float64))
    seed = torch.tensor([2.9696, -1.8938, 2.1777, -1.8547, -1.5708, 1.3988], dtype=torch.float64)
    q, ok = robot.inverse_kinematics(pose[None], seed[None])
    assert bool(ok[0])
    return q[0].tolist()


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("train")
    prog = root / "peg.spi"
    prog.write_text(PEG_PROGRAM)
    scene = load_scene(ROOT / "examples/scenes/engine_block.toml")
    out = root / "data"
    record_dataset(prog, scene, None, range(10), out, vary=VARY, start_q=tip_above_hole())
    return out


def run_train(args: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(args)
        except SystemExit as exc:
            code = exc.code
    return code, out.getvalue(), err.getvalue()


def test_recordings_are_csv_with_a_sidecar_of_arguments(data_dir: Path) -> None:
    csvs = sorted(data_dir.glob("*.csv"))
    assert len(csvs) == 10
    forces = set()
    for f in csvs:
        side = json.loads(f.with_suffix(".json").read_text())
        rec = read_rtde_csv(f)
        names = [s["name"] for s in side["statements"]]
        assert names[:2] == ["set_tcp", "SpiralSearch"]
        search = side["statements"][1]
        assert search["args"]["spiral_extents"] == [0.004, 0.004] and search["args"]["pitch"] == 0.001
        assert search["args"]["contact_force"] == pytest.approx(side["vary"]["contact_force"], abs=1e-9)
        assert 5.0 <= search["args"]["contact_force"] <= 30.0
        assert (rec.statement == search["record"]).any()
        assert bool(rec.success[rec.statement == search["record"]][-1]) == search["success"]
        forces.add(round(search["args"]["contact_force"], 6))
    assert len(forces) == 10                 # a new draw per seed


def test_samples_pair_the_prior_with_the_recording(data_dir: Path) -> None:
    samples = load_samples(data_dir, Insert(), "Insert", samples=16)
    assert 0 < len(samples) <= 10
    s = samples[0]
    assert s.pos.shape == (16, 3) and s.wrench.shape == (16, 6) and s.prior.tcp.shape == (1, 16, 4, 4)
    assert s.duration > 0 and s.success in (0.0, 1.0)
    # the prior starts where the recording starts
    assert torch.allclose(s.prior.tcp[0, 0, :3, 3], torch.as_tensor(s.pos[0], dtype=torch.float64), atol=1e-4)


def test_residual_reduces_the_held_out_error_of_the_spiral_search(data_dir: Path) -> None:
    model, report = train(SpiralSearch(), "SpiralSearch", data_dir, epochs=40, val_frac=0.3, seed=0,
                          progress=False)
    prior, resid = report["prior"], report["residual"]
    assert report["heldout_statements"] >= 2 and report["train_statements"] >= 5
    assert resid["traj_mse"] < prior["traj_mse"]
    assert resid["eos_bce"] + resid["success_bce"] < prior["eos_bce"] + prior["success_bce"]


def test_cli_trains_saves_and_is_deterministic(data_dir: Path, tmp_path: Path) -> None:
    outs = []
    for name in ("a.pt", "b.pt"):
        code, out, err = run_train(["Insert", "--data", str(data_dir), "--out", str(tmp_path / name),
                                    "--epochs", "30", "--seed", "3", "--val-frac", "0.3"])
        assert code == 0, err
        outs.append(out)
    assert "train Insert" in err and "val=" in err                # the progress bar with both losses
    lines = outs[0].strip().splitlines()
    assert lines[0].startswith("held-out prediction error, Insert")
    assert any(line.startswith("prior+residual") for line in lines)
    report = json.loads(lines[-1])
    assert report["residual"]["traj_mse"] < report["prior"]["traj_mse"]
    assert outs[0] == outs[1].replace("b.pt", "a.pt")
    a, b = load_model(tmp_path / "a.pt"), load_model(tmp_path / "b.pt")
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k])


def test_save_load_round_trip_and_use_as_skill_residual(data_dir: Path, tmp_path: Path) -> None:
    model, _ = train(Insert(), "Insert", data_dir, epochs=5, progress=False)
    path = tmp_path / "insert.pt"
    save_model(model, path)
    loaded = load_model(path)
    assert isinstance(loaded, ResidualModel) and loaded.config == model.config
    ctx = SkillContext(robot=Robot.ur5(elbow_limit=3.141592653589793))
    state = RobotState(torch.tensor([START_Q], dtype=torch.float64))
    force = torch.tensor(20.0, dtype=torch.float64, requires_grad=True)
    args = {"depth": torch.tensor(0.02, dtype=torch.float64), "pushing_force": force,
            "speed": torch.tensor(0.01, dtype=torch.float64)}
    stmt = Statement(0, "Insert", 1)
    prior = Insert()(stmt, args, state, ctx)
    skill = Insert()
    skill.residual = loaded
    out = skill(stmt, args, state, ctx)
    ref = model(prior, args, state)
    assert torch.allclose(out.duration, ref.duration) and torch.allclose(out.tcp, ref.tcp)
    assert not torch.allclose(out.duration, prior.duration)     # trained: it corrects the prior
    (out.duration.sum() + out.success.sum()).backward()
    assert force.grad is not None and torch.isfinite(force.grad)


def test_untrained_model_is_the_prior() -> None:
    model = ResidualModel({"skill": "Insert", "args": [["depth", 1], ["pushing_force", 1], ["speed", 1]]})
    ctx = SkillContext(robot=Robot.ur5())
    state = RobotState(torch.tensor([START_Q], dtype=torch.float64))
    args = {"depth": torch.tensor(0.02, dtype=torch.float64), "pushing_force": torch.tensor(20.0, dtype=torch.float64),
            "speed": torch.tensor(0.01, dtype=torch.float64)}
    prior = Insert()(Statement(0, "Insert", 1), args, state, ctx)
    out = model(prior, args, state)
    assert torch.allclose(out.tcp, prior.tcp) and torch.allclose(out.wrench, prior.wrench)
    assert torch.allclose(out.duration, prior.duration) and torch.allclose(out.success, prior.success, atol=1e-6)


def test_load_residuals_attaches_models_from_the_config(tmp_path: Path) -> None:
    model = ResidualModel({"skill": "SpiralSearch", "args": [["spiral_extents", 2], ["contact_force", 1]]})
    (tmp_path / "models").mkdir()
    save_model(model, tmp_path / "models" / "spiral.pt")
    cfg = parse_config('[skills.residual]\nSpiralSearch = "models/spiral.pt"\n', str(tmp_path / "job.toml"))
    skills = {"SpiralSearch": SpiralSearch(), "Insert": Insert()}
    load_residuals(cfg, skills)
    assert isinstance(skills["SpiralSearch"].residual, ResidualModel)
    assert skills["Insert"].residual is None
    bad = parse_config('[skills.residual]\nScrew = "models/spiral.pt"\n', str(tmp_path / "job.toml"))
    with pytest.raises(ConfigError, match="unknown skill 'Screw'"):
        load_residuals(bad, skills)
    wrong = parse_config('[skills.residual]\nInsert = "models/spiral.pt"\n', str(tmp_path / "job.toml"))
    with pytest.raises(ConfigError, match="trained for SpiralSearch"):
        load_residuals(wrong, skills)
    load_residuals(None, skills)                                  # no config: nothing to do


def test_load_model_rejects_other_files(tmp_path: Path) -> None:
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ConfigError, match="not a spidp residual model"):
        load_model(tmp_path / "other.pt")
    (tmp_path / "junk.pt").write_text("not a model")
    with pytest.raises(ConfigError, match="not a spidp residual model"):
        load_model(tmp_path / "junk.pt")
    with pytest.raises(ConfigError, match="no such residual model"):
        load_model(tmp_path / "missing.pt")


def test_cli_errors(data_dir: Path, tmp_path: Path) -> None:
    code, _, err = run_train(["Screw", "--data", str(data_dir), "--out", str(tmp_path / "m.pt")])
    assert code == 2 and "unknown skill 'Screw'" in err and "SpiralSearch" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = run_train(["Insert", "--data", str(empty), "--out", str(tmp_path / "m.pt")])
    assert code == 2 and "no recordings" in err
    code, _, err = run_train(["Insert", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "m.pt")])
    assert code == 2 and "no such data folder" in err
    code, _, err = run_train(["MoveArm", "--data", str(data_dir), "--out", str(tmp_path / "m.pt"), "--epochs", "1"])
    assert code == 2 and "no MoveArm statement" in err
    code, _, err = run_train(["Insert", "--data", str(data_dir)])
    assert code == 2 and "--out" in err
    assert not (tmp_path / "m.pt").exists()


def test_cli_generate(tmp_path: Path) -> None:
    prog = tmp_path / "peg.spi"
    prog.write_text(PROGRAM)
    q = ",".join(repr(x) for x in START_Q)
    code, out, err = run_train(["--generate", str(prog), "--scene", str(ROOT / "examples/scenes/engine_block.toml"),
                                "--data", str(tmp_path / "d"), "--seeds", "2", "--vary", "pushing_force=10:40",
                                "--start", q])
    assert code == 0, err
    assert json.loads(out)["recordings"] == 2
    assert len(list((tmp_path / "d").glob("*.json"))) == 2
    code, _, err = run_train(["--generate", str(prog), "--data", str(tmp_path / "e"), "--vary", "nothing=1:2"])
    assert code == 2 and "not a literal parameter" in err


def test_cli_generates_mujoco_recordings_the_trainer_reads(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    prog = tmp_path / "peg.spi"
    prog.write_text(PEG_PROGRAM)
    q = ",".join(repr(x) for x in tip_above_hole())
    code, out, err = run_train(["--generate", str(prog), "--scene", str(ROOT / "examples/scenes/engine_block.toml"),
                                "--data", str(tmp_path / "mj"), "--seeds", "3", "--vary", "contact_force=10:20",
                                "--start", q, "--executor", "mujoco"])
    assert code == 0, err
    assert json.loads(out) == {"recordings": 3, "data": str(tmp_path / "mj"), "executor": "mujoco"}
    pressed = []
    for f in sorted((tmp_path / "mj").glob("*.csv")):
        side = json.loads(f.with_suffix(".json").read_text())
        assert side["executor"] == "mujoco" and side["tcp"] == pytest.approx([0, 0, 0.10, 0, 0, 0], abs=1e-12)
        search = next(s for s in side["statements"] if s["name"] == "SpiralSearch")
        assert 10.0 <= search["args"]["contact_force"] <= 20.0
        rec = read_rtde_csv(f)
        rows = rec.statement == search["record"]
        assert rows.any()
        pressed.append(float(rec.force[rows, 2].max()))
    # seeds 0 and 1 move the block by 1.1 and 0.1 mm: the peg drops straight in; seed 2 by 1.9 mm
    # (more than the 1.5 mm capture): the peg lands on the top face and presses on it
    assert pressed[0] == pressed[1] == 0.0 and pressed[2] > 5.0
    samples = load_samples(tmp_path / "mj", SpiralSearch(), "SpiralSearch", samples=16)
    assert len(samples) == 3
    for s in samples:      # the prior, evaluated with the recorded TCP offset, starts where MuJoCo's run did
        assert torch.allclose(s.prior.tcp[0, 0, :3, 3], torch.as_tensor(s.pos[0], dtype=torch.float64), atol=1e-3)
    code, _, err = run_train(["--generate", str(prog), "--data", str(tmp_path / "x"), "--executor", "bullet"])
    assert code == 2 and "invalid choice" in err


def test_learned_loop_reduced(tmp_path: Path) -> None:
    """bench/experiments/learned_loop.py end to end on a tiny case: MuJoCo recordings, both skills
    trained, the program optimized with and without the residuals, every program run on held-out
    seeds, and the generated section written into a document between its markers."""
    pytest.importorskip("mujoco")
    import argparse
    import importlib.util

    spec = importlib.util.spec_from_file_location("learned_loop", ROOT / "bench" / "experiments" / "learned_loop.py")
    loop = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(loop)
    args = argparse.Namespace(runs=4, eval_seeds=1, epochs=5, iterations=1, executor="mujoco", workdir=str(tmp_path))
    res = loop.run(args)
    assert sorted(res["trained"]) == ["Insert", "SpiralSearch"]
    assert all((tmp_path / f"{k}.pt").exists() for k in res["trained"])
    assert len(list((tmp_path / "data").glob("run_*.json"))) == 4
    rows = res["programs"]
    assert list(rows) == ["initial", "optimized, prior", "optimized, prior + residual"]
    for row in rows.values():
        assert [r["seed"] for r in row["runs"]] == [loop.EVAL_SEED0]       # never among the recordings
        assert row["predicted_prior"]["SpiralSearch_s"] > 0
        # the residual changes what the shadow predicts for the same parameters
        assert row["predicted_learned"]["SpiralSearch_s"] != row["predicted_prior"]["SpiralSearch_s"]
    doc = tmp_path / "doc.md"
    doc.write_text("# hand-written\n")
    for _ in range(2):                                   # a second write replaces the section
        loop.write_section(doc, loop.section(res), "mujoco")
    text = doc.read_text()
    assert text.startswith("# hand-written\n") and text.count("## The loop on the MuJoCo executor") == 1
