"""`avic hw calibrate` against emulated EPOS4s on python-can's virtual bus (one process): the
emulated arm held at a known pose (EmulatedArm.move_by_hand, the drives disabled), the drives'
encoders with offsets and directions of their own (the emulator's scalings), the parameters
deliberately wrong. The written file, read back through the bridge's scaling
(DriveConfig.from_scenario, units.JointScaling), gives the pose to within one increment; a move
by hand gives the directions. Then scripts/run_hw.sh takes the file (--calibration)."""
import itertools
import os

import can
import numpy as np
import pytest

from avic_bringup.cli import main
from avic_control import yaml_loader
from avic_control.build import initial_configuration
from avic_control.scenario import load_scenario
from avic_hw_bridge.emulated.profiles import build_emulator
from avic_hw_bridge.hardware import DriveConfig
from avic_hw_bridge.units import JointScaling
from ros_processes import REPO_ROOT

RUN_HW = str(REPO_ROOT / "scripts" / "run_hw.sh")
TRUE_OFFSETS = [0.7, -1.1, 0.25]        # what the drives' encoders count from (rad at increment 0)
WRONG_OFFSETS = [0.3, -0.2, 0.1]        # what the parameters say
POSE = [-0.6, 1.9, 0.5]                 # inside the flat scenario's joint limits
_channels = itertools.count()


class Drives:
    """Emulated EPOS4s (nodes 1..3) on a virtual bus, their encoders scaled by `directions` and
    TRUE_OFFSETS."""

    def __init__(self, directions=(1, 1, 1)):
        self.scenario = load_scenario("flat")
        self.channel = f"avic-calibrate-{os.getpid()}-{next(_channels)}"
        base = DriveConfig.from_scenario(self.scenario).scalings[0]
        self.scalings = [JointScaling(base.counts_per_rev, base.gear_ratio, d, off)
                         for d, off in zip(directions, TRUE_OFFSETS)]
        self.emulator = build_emulator("epos4", can.Bus(interface="virtual", channel=self.channel), self.scenario,
                                       scalings=self.scalings).start()

    def increments(self) -> list[int]:
        """What each drive counts now (the emulator's 0x6064)."""
        return [sc.rad_to_inc(float(q)) for sc, q in zip(self.scalings, self.emulator.sampled[0])]

    def close(self):
        self.emulator.close()


@pytest.fixture
def drives():
    d = Drives()
    yield d
    d.close()


@pytest.fixture
def reversed_drives():
    d = Drives(directions=(1, -1, 1))
    yield d
    d.close()


def params_file(tmp_path, **values):
    lines = ["servo_bridge:", "  ros__parameters:"] + [f"    {k}: {v}" for k, v in values.items()]
    path = tmp_path / "wrong.yaml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def calibrate(drives, tmp_path, *extra, params=None):
    out = tmp_path / "calibration.yaml"
    code = main(["hw", "calibrate", "--interface", "virtual", "--channel", drives.channel,
                 "--params-file", params or params_file(tmp_path, offsets_rad=WRONG_OFFSETS), "--out", str(out),
                 *extra])
    return code, out


def written(out):
    p = yaml_loader.read(out)["servo_bridge"]["ros__parameters"]
    assert set(p) == {"offsets_rad", "directions"}
    assert all(isinstance(v, float) for v in p["offsets_rad"]) and all(isinstance(v, int) for v in p["directions"])
    return p


def read_by_the_bridge(drives, p) -> list[float]:
    """The joint angles the bridge's scaling makes of the drives' counts with the written file."""
    cfg = DriveConfig.from_scenario(drives.scenario, offsets_rad=p["offsets_rad"], directions=p["directions"])
    return [sc.inc_to_rad(inc) for sc, inc in zip(cfg.scalings, drives.increments())]


def one_increment(drives) -> float:
    return 1.0 / abs(drives.scalings[0].inc_per_rad)


class Hand:
    """A stdin whose every line is an Enter after the next move by hand: moves[k] the joint
    offsets (rad) added to the arm's pose before the k-th answer (None: the arm left alone)."""

    def __init__(self, drives, moves):
        self.drives, self.moves, self.answers = drives, list(moves), 0

    def readline(self):
        move = self.moves[self.answers]
        self.answers += 1
        if move is not None:
            q = np.asarray(self.drives.emulator.arm.plant.q) + np.asarray(move)
            self.drives.emulator.move_by_hand(q)
        return "\n"


def test_yes_at_the_start_pose_writes_offsets_that_read_that_pose(drives, tmp_path, capsys):
    code, out = calibrate(drives, tmp_path, "--yes", "--keep-directions")
    assert code == 0, capsys.readouterr().err
    p = written(out)
    q0 = initial_configuration(drives.scenario)
    got = read_by_the_bridge(drives, p)
    assert np.max(np.abs(np.asarray(got) - q0)) <= one_increment(drives), (got, q0)
    assert p["offsets_rad"] == pytest.approx(TRUE_OFFSETS, abs=one_increment(drives))
    assert p["directions"] == [1, 1, 1]
    # with the parameters' wrong offsets the same counts read elsewhere: the file changed something
    wrong = read_by_the_bridge(drives, {"offsets_rad": WRONG_OFFSETS, "directions": [1, 1, 1]})
    assert np.max(np.abs(np.asarray(wrong) - q0)) > 0.1
    report = capsys.readouterr().out.splitlines()
    assert report[0] == "joint  node  increments at pose  direction  offset_rad (was)"
    assert report[1].split()[:3] == ["1", "1", str(drives.increments()[0])]
    assert report[1].endswith(f"{p['offsets_rad'][0]:.6f} ({WRONG_OFFSETS[0]:.6f})")


def test_a_pose_given_with_the_arm_moved_there_by_hand(drives, tmp_path, capsys):
    drives.emulator.move_by_hand(POSE)
    code, out = calibrate(drives, tmp_path, "--yes", "--keep-directions", f"--pose={','.join(map(str, POSE))}")
    assert code == 0, capsys.readouterr().err
    got = read_by_the_bridge(drives, written(out))
    assert np.max(np.abs(np.asarray(got) - POSE)) <= one_increment(drives), got


def test_moves_by_hand_give_the_directions_and_a_reversed_one_is_found(reversed_drives, tmp_path, monkeypatch, capsys):
    drives = reversed_drives
    drives.emulator.move_by_hand(POSE)
    hand = Hand(drives, [None, [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]])   # at the pose, then each joint +
    monkeypatch.setattr("sys.stdin", hand)
    code, out = calibrate(drives, tmp_path, f"--pose={','.join(map(str, POSE))}",
                          params=params_file(tmp_path, offsets_rad=WRONG_OFFSETS, directions=[1, 1, 1]))
    err = capsys.readouterr()
    assert code == 0, err.err
    assert hand.answers == 4
    p = written(out)
    assert p["directions"] == [1, -1, 1]
    assert p["offsets_rad"] == pytest.approx(TRUE_OFFSETS, abs=one_increment(drives))
    assert "-1 (was +1)" in err.out.splitlines()[2]
    # the arm is now 0.05 rad past the pose on every joint: the file reads it so
    got = read_by_the_bridge(drives, p)
    assert np.max(np.abs(np.asarray(got) - (np.asarray(POSE) + 0.05))) <= one_increment(drives), got
    assert err.err.count("in its positive direction") == 3


def test_all_at_once_one_confirmation(reversed_drives, tmp_path, monkeypatch, capsys):
    hand = Hand(reversed_drives, [None, [0.03, 0.03, 0.03]])
    monkeypatch.setattr("sys.stdin", hand)
    code, out = calibrate(reversed_drives, tmp_path, "--all-at-once")
    assert code == 0, capsys.readouterr().err
    assert written(out)["directions"] == [1, -1, 1] and hand.answers == 2


def test_a_joint_that_did_not_move_is_named_and_nothing_is_written(drives, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("sys.stdin", Hand(drives, [None, [0.05, 0, 0], None, [0, 0, 0.05]]))
    code, out = calibrate(drives, tmp_path)
    err = capsys.readouterr().err
    assert code == 1
    assert err.splitlines()[-1] == ("avic hw calibrate: joint 2 (node 2) did not move: 0 increments, less than "
                                    "0.01 rad; nothing written")
    assert not out.exists()


def test_a_node_that_does_not_answer_is_named(drives, tmp_path, capsys):
    code, out = calibrate(drives, tmp_path, "--yes", "--keep-directions", "--node-ids", "1,2,4")
    err = capsys.readouterr().err
    assert code == 1
    assert err.splitlines()[-1].startswith("avic hw calibrate: node(s) 4 did not answer an SDO read of 0x6064")
    assert not out.exists()


def test_ctrl_c_writes_nothing_and_exits_130(drives, tmp_path, monkeypatch, capsys):
    class Interrupting:
        def readline(self):
            raise KeyboardInterrupt

    monkeypatch.setattr("sys.stdin", Interrupting())
    code, out = calibrate(drives, tmp_path)
    assert code == 130
    assert capsys.readouterr().err.splitlines()[-1] == "avic hw calibrate: interrupted: nothing written"
    assert not out.exists() and list(tmp_path.glob(".calibration*")) == []


@pytest.mark.parametrize("args, message", [
    (["--pose", "0.1,0.2"], "--pose [0.1, 0.2]: needs 3 joint angles, one per joint"),
    (["--pose", "0.1,x,0.2"], "argument --pose: expected joint angles in rad separated by commas, got '0.1,x,0.2'"),
    (["--pose", "0,9,0"], "--pose: joint 2 at 9.0 rad is outside its limits"),
    (["--node-ids", "1,1,2"], "argument --node-ids: expected distinct node ids 1..127 separated by commas, got '1,1,2'"),
    (["--node-ids", "1,2"], "node ids [1, 2]: need 3, one per joint of the 3R arm"),
    (["--params-file", "/nonexistent/x.yaml"], "--params-file /nonexistent/x.yaml: No such file or directory"),
    (["--profile", "myrio"], "profile 'myrio': calibrate reads CiA 402 drives (epos4) only"),
], ids=["pose-count", "pose-text", "pose-limits", "ids-twice", "ids-count", "params-missing", "myrio"])
def test_bad_input_is_one_line_and_exit_2(drives, tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exited:
        code = main(["hw", "calibrate", "--interface", "virtual", "--channel", drives.channel, "--yes",
                     "--out", str(tmp_path / "c.yaml"), *args])
        raise SystemExit(code)
    err = capsys.readouterr().err.strip().splitlines()
    assert exited.value.code == 2
    assert message in err[-1] and (len(err) == 1 or err[0].startswith("usage: ")), err
    assert not (tmp_path / "c.yaml").exists()


def test_an_existing_file_is_kept_without_force(drives, tmp_path, capsys):
    out = tmp_path / "calibration.yaml"
    out.write_text("mine\n")
    code, _ = calibrate(drives, tmp_path, "--yes", "--keep-directions")
    assert (code, out.read_text()) == (2, "mine\n")
    assert capsys.readouterr().err == f"avic hw calibrate: --out {out}: exists (--force replaces it)\n"
    code, _ = calibrate(drives, tmp_path, "--yes", "--keep-directions", "--force")
    assert code == 0 and written(out)["directions"] == [1, 1, 1]


def test_run_hw_takes_the_written_file(ros_processes, tmp_path):
    """A calibration against drives whose encoders count as the emulated drives of run_hw.sh
    --emulate do (offset 0, direction +1): run_hw.sh --calibration passes it to servo_bridge,
    which validates every parameter at its start, and the run completes."""
    scenario = load_scenario("flat")
    drives = Drives.__new__(Drives)
    drives.scenario = scenario
    drives.channel = f"avic-calibrate-{os.getpid()}-{next(_channels)}"
    drives.scalings = DriveConfig.from_scenario(scenario).scalings
    drives.emulator = build_emulator("epos4", can.Bus(interface="virtual", channel=drives.channel), scenario,
                                     scalings=drives.scalings).start()
    try:
        code, calibration = calibrate(drives, tmp_path, "--yes", "--keep-directions")
    finally:
        drives.close()
    assert code == 0
    assert max(map(abs, written(calibration)["offsets_rad"])) <= one_increment(drives)
    out = tmp_path / "run"
    script = ros_processes.start("run_hw", ["bash", RUN_HW, "flat", "--emulate", "--duration", "0.3",
                                            "--calibration", str(calibration), "--out", str(out)])
    assert script.wait(300) == 0, script.stderr()[-3000:]
    assert f"run_hw.sh: servo_bridge calibration (offsets_rad, directions): {calibration}\n" in script.stderr()


def test_run_hw_refuses_a_calibration_it_cannot_read(tmp_path):
    """--calibration is checked with the arguments, as --params-file is: one line, exit 2, nothing
    started (no run directory)."""
    import subprocess

    missing = tmp_path / "calibration.yaml"
    done = subprocess.run(["bash", RUN_HW, "flat", "--emulate", "--calibration", str(missing), "--out",
                           str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert (done.returncode, done.stderr) == (2, f"run_hw.sh: --calibration {missing}: no such file\n")
    assert not (tmp_path / "run").exists()
