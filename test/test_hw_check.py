"""`avic hw check` against emulated drives on python-can's virtual bus (one process): three EPOS4s
ok, a node id nobody answers, each fault the emulator can show (emulated.profiles) named in one
line of `problems` with exit 1, a rate the bus cannot carry, the myRIO profile, bad input; and the
bus budget's frame arithmetic by hand."""
import itertools
import json
import os
import socket
import subprocess
import sys
import time

import can
import pytest

from avic_bringup.cli import main
from avic_control.scenario import load_scenario
from avic_hw_bridge.commissioning.budget import budget, frame_bits
from avic_hw_bridge.emulated.profiles import build_emulator
from avic_hw_bridge.nodes.drive_emulator import DEFAULT_GROUP
from ros_processes import RosProcessGroup

_channels = itertools.count()
HEARTBEAT_MS = 50
INC_RAD = 2 * 3.141592653589793 / (4096 * 60)     # one increment at the joint
SDO_TIMEOUT = ["--sdo-timeout", "1.5"]            # generous: a loaded machine delays the emulator's answers


@pytest.fixture
def drives():
    """Factory: the emulated drives of `profile` on a virtual bus of their own (EPOS4: heartbeat
    50 ms from power-up, as a drive configured and saved before), and that bus's check options."""
    made = []

    def make(profile="epos4"):
        channel = f"hw-check-{os.getpid()}-{next(_channels)}"
        emulator = build_emulator(profile, can.Bus(interface="virtual", channel=channel), load_scenario("flat"),
                                  heartbeat_ms=HEARTBEAT_MS).start()
        made.append(emulator)
        return emulator, ["--interface", "virtual", "--channel", channel, "--profile", profile]

    yield make
    for emulator in made:
        emulator.close()


def check(capsys, options, *more):
    code = main(["hw", "check", *options, *SDO_TIMEOUT, "--json", *more])
    out, err = capsys.readouterr()
    return code, json.loads(out), err


def test_three_emulated_epos4s_are_ok_and_read_as_the_arm_stands(capsys, drives):
    emulator, options = drives()
    code, result, err = check(capsys, options, "--rate", "500")
    assert (code, result["ok"], err) == (0, True, "")
    assert [(r["node_id"], r["joint"], r["ok"], r["problems"]) for r in result["nodes"]] == [
        (1, 1, True, []), (2, 2, True, []), (3, 3, True, [])]
    q = emulator.arm.plant.q
    for r in result["nodes"]:
        assert r["answers"] and r["nmt_state"] == "PRE-OPERATIONAL" and r["cia402_state"] == "SWITCH ON DISABLED"
        assert r["device_type"] == "0x00020192" and r["identity"]["vendor_id"] == "0x000000FB"
        assert r["versions"] == {"device name": "EPOS4 (avic emulated)", "hardware version": None,
                                 "software version": "avic drive emulator"}
        assert (r["error_register"], r["error_history"], r["emcy"], r["csp_supported"]) == ("0x00", [], [], True)
        assert r["heartbeat"]["producer_ms"] == HEARTBEAT_MS and r["heartbeat"]["received"] >= 1
        assert r["pdos"]["TPDO1"]["mapping"] == ["0x6041:00/16", "0x6064:00/32"]
        assert all(p["bridge_fits"] for p in r["pdos"].values())
        pos = r["position"]
        assert abs(pos["rad"] - float(q[r["joint"] - 1])) <= INC_RAD and pos["within"] and pos["limits_rad"] == [-2.8, 2.8]
    assert result["bus"]["ok"] and result["bus"]["problems"] == []
    assert result["bus"]["name"] == f"python-can virtual bus {options[3]!r} (this process only)"


def test_a_drive_emulator_process_on_the_emulated_bus_is_three_nodes_ok(tmp_path):
    """`avic hw check` as a user runs it, against `drive_emulator` (3 EPOS4s, heartbeat 50 ms from
    power-up: --heartbeat-ms) on avic_udp; then with a fourth node id that nobody answers."""
    from avic_ros.env import free_domain_id

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    group = RosProcessGroup(free_domain_id(), tmp_path)
    try:
        emulator = group.start_module("drive_emulator", "avic_hw_bridge.nodes.drive_emulator", "--profile", "epos4",
                                      "--heartbeat-ms", "50", "--channel", DEFAULT_GROUP, "--port", port,
                                      "--netft-port", "0")
        emulator.wait_for_output(r"^READY", 60)
        argv = [sys.executable, "-m", "avic_bringup.cli", "hw", "check", "--interface", "avic_udp", "--channel",
                DEFAULT_GROUP, "--udp-port", port, "--rate", "500", "--json", *SDO_TIMEOUT]
        done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        result = json.loads(done.stdout)
        assert (done.returncode, result["ok"], done.stderr) == (0, True, "")
        assert [(r["node_id"], r["ok"], r["nmt_state"]) for r in result["nodes"]] == [
            (1, True, "PRE-OPERATIONAL"), (2, True, "PRE-OPERATIONAL"), (3, True, "PRE-OPERATIONAL")]
        assert all(r["heartbeat"]["received"] >= 1 for r in result["nodes"])
        done = subprocess.run([*argv, "--node-ids", "1,2,3,4"], capture_output=True, text=True, timeout=120)
        assert done.returncode == 1
        assert [(r["node_id"], r["problems"][:1]) for r in json.loads(done.stdout)["nodes"] if not r["ok"]] == [
            (4, ["does not answer (no SDO answer in 1.5 s; no heartbeat either): check its power, node id, bit rate "
                 "and the bus's termination"])]
        assert emulator.running(), emulator.stderr()[-2000:]
    finally:
        group.stop_all()


def test_a_bus_that_cannot_be_opened_is_one_line_exit_1(capsys):
    assert main(["hw", "check", "--interface", "socketcan", "--channel", "nosuch0"]) == 1
    out, err = capsys.readouterr()
    assert out == "" and len(err.splitlines()) == 1
    assert err.startswith("avic hw check: the socketcan nosuch0 (the bit rate set on the link: ip link set nosuch0 "
                          "type can bitrate N): cannot be opened: ")


def test_a_fourth_node_id_that_nobody_answers_is_named(capsys, drives):
    _, options = drives()
    code, result, _ = check(capsys, options, "--node-ids", "1,2,3,4", "--rate", "250")
    assert (code, result["ok"]) == (1, False)
    assert [r["ok"] for r in result["nodes"]] == [True, True, True, False]
    four = result["nodes"][3]
    assert (four["node_id"], four["joint"], four["answers"]) == (4, None, False)
    assert four["problems"] == ["does not answer (no SDO answer in 1.5 s; no heartbeat either): check its power, "
                                "node id, bit rate and the bus's termination"]
    assert result["bus"]["ok"]


FAULTS = [
    ("device_type", {"value": 0x00020191}, "device type 0x00020191: device profile 401, not CiA 402"),
    ("identity", {"value": 0x123}, "identity: vendor-ID 0x00000123, expected 0x000000FB (maxon, the EPOS4's)"),
    ("error_history", {"code": 0x8611}, "error history 0x1003: 1 entry, newest first: 0x8611 following error"),
    ("pdo_mapping", {}, "TPDO2: 0x1801 and 0x1A01 not on the drive: the bridge's PDO set does not fit"),
    ("heartbeat_silent", {}, f"heartbeat: 0x1017 = {HEARTBEAT_MS} ms, but none came in"),
    ("encoder_offset", {"offset_rad": 3.0}, "inc = "),
    ("heartbeat_loss", {}, "does not answer (no SDO answer in 1.5 s; no heartbeat either)"),
]


@pytest.mark.parametrize("kind, kw, line", FAULTS, ids=[f[0] for f in FAULTS])
def test_each_fault_is_one_line_of_its_node_and_exit_1(capsys, drives, kind, kw, line):
    emulator, options = drives()
    emulator.inject(kind, 1, **kw)
    code, result, _ = check(capsys, options, "--rate", "500")
    assert (code, result["ok"], result["bus"]["ok"]) == (1, False, True)
    assert [r["ok"] for r in result["nodes"]] == [True, False, True]
    problems = result["nodes"][1]["problems"]
    assert len(problems) == 1 and line in problems[0], problems


def test_a_stopped_node_is_sent_to_pre_operational_and_read(capsys, drives):
    """NMT STOPPED has no SDO (CiA 301): the check sends that node, and only it, the NMT command to
    enter PRE-OPERATIONAL once its heartbeat says STOPPED, then reads it as any other."""
    emulator, options = drives()
    with can.Bus(interface="virtual", channel=options[3]) as bus:
        bus.send(can.Message(arbitration_id=0, data=[0x02, 2], is_extended_id=False))   # NMT stop, node 2
    assert _wait(lambda: emulator.drives[1].node.nmt.state == "STOPPED")
    code, result, _ = check(capsys, options, "--rate", "500")
    assert (code, [r.get("nmt_pre_operational_sent", False) for r in result["nodes"]]) == (0, [False, True, False])
    assert [r["nmt_state"] for r in result["nodes"]] == ["PRE-OPERATIONAL"] * 3
    assert result["nodes"][1]["device_type"] == "0x00020192"


def _wait(predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.01)
    return predicate()


def test_an_encoder_off_by_its_offset_reads_outside_the_limits(capsys, drives):
    emulator, options = drives()
    q = float(emulator.arm.plant.q[1])
    emulator.inject("encoder_offset", 1, offset_rad=3.0)
    _, result, _ = check(capsys, options, "--rate", "500")
    pos = result["nodes"][1]["position"]
    assert abs(pos["rad"] - (q + 3.0)) <= INC_RAD and pos["within"] is False
    assert "rad, outside the joint's limits [-2.8, 2.8] rad" in result["nodes"][1]["problems"][0]


def test_on_an_emulated_bus_the_budget_is_a_note_of_what_a_real_bus_would_carry(capsys, drives):
    _, options = drives()
    code, result, _ = check(capsys, options)         # the scenario's 1 kHz
    assert (code, result["ok"], result["bus"]["ok"], result["bus"]["problems"]) == (0, True, True, [])
    assert result["bus"]["notes"] == [
        "the virtual bus has no bit time, so this is no problem here; on a real bus at 1000000 bit/s: 1000 Hz: the "
        "bus cannot carry it: " + result["bus"]["notes"][0].split("the bus cannot carry it: ", 1)[1]]
    assert result["bus"]["notes"][0].endswith("the highest rate that holds is 500 Hz")


def test_a_rate_the_bus_cannot_carry_is_named_with_the_highest_that_holds(capsys, drives):
    _, options = drives()
    code, result, _ = check(capsys, options, "--rate", "1000", "--bitrate", "1000000")
    assert (code, result["ok"]) == (1, False)
    assert all(r["ok"] for r in result["nodes"])
    b = result["bus"]
    # per cycle 3 RPDO1 + 3 TPDO1 (6 bytes: 115 bits), SYNC (55), 3/4 TPDO2 (115): 831.25 bits; heartbeats of
    # 3 drives and the master (65 bits) 20 times a second: 5200 bit/s
    assert b["bits_per_cycle"] == 831.25 and b["bits_per_s_besides"] == 5200
    assert b["load"] == pytest.approx((831.25 * 1000 + 5200) / 1e6, abs=1e-4)
    assert b["feedback_ms"] == pytest.approx((135 + 3 * 115 + 55 + 3 * 115) / 1000)
    assert b["max_rate_hz"] == 500
    assert len(b["problems"]) == 1 and b["problems"][0].startswith("1000 Hz: the bus cannot carry it: load 84% ")
    assert b["problems"][0].endswith("the highest rate that holds is 500 Hz")


def test_frame_bits_with_worst_case_stuffing():
    assert [frame_bits(s) for s in (0, 1, 6, 8)] == [55, 65, 115, 135]


def test_budget_of_the_myrio_and_a_slower_bus():
    b = budget("myrio", 3, 1_000_000, 500.0)
    # 3 setpoints + 3 feedbacks + 0.3 telemetry frames of 8 bytes (135 bits) a cycle
    assert b["bits_per_cycle"] == pytest.approx(6.3 * 135) and b["ok"]
    slow = budget("epos4", 3, 250_000, 500.0)
    assert not slow["ok"] and slow["max_rate_hz"] == 1000 / 8


def test_a_rate_whose_period_is_not_whole_ms_is_named_for_the_epos4():
    b = budget("epos4", 3, 1_000_000, 400.0)
    assert b["problems"] == ["400 Hz: EPOS4's interpolation period 0x60C2 is a whole number of ms (1..255): "
                             "servo_bridge refuses a period of 2.5 ms"]


def test_the_myrio_joints_answer_and_read_as_the_arm_stands(capsys, drives):
    emulator, options = drives("myrio")
    code, result, _ = check(capsys, options, "--rate", "500")
    assert (code, result["ok"]) == (0, True), result
    assert result["not_checked"].startswith("identity, device type, versions, error history, PDO mapping and heartbeat")
    q = emulator.arm.plant.q
    for r in result["nodes"]:
        assert r["answers"] and r["problems"] == [] and r["feedback_frames"] >= 1
        assert abs(r["position"]["rad"] - float(q[r["joint"] - 1])) <= INC_RAD


def test_a_second_myrio_check_after_a_pause_finds_the_disabled_joints_as_the_first_did(capsys, drives):
    """The protocol's setpoint watchdog stops enabled joints only; the emulated myRIO flagged the
    disabled ones too after any gap, so a second check failed on a WATCHDOG the first had left."""
    _, options = drives("myrio")
    assert check(capsys, options, "--rate", "500")[0] == 0
    time.sleep(0.2)     # four watchdog times without setpoints
    code, result, _ = check(capsys, options, "--rate", "500")
    assert (code, [r["status"] for r in result["nodes"]]) == (0, ["status 0x00 (disabled)"] * 3)


def test_a_myrio_joint_that_does_not_answer_is_named(capsys, drives):
    emulator, options = drives("myrio")
    emulator.inject("heartbeat_loss", 2)
    code, result, _ = check(capsys, options, "--rate", "500")
    assert (code, [r["ok"] for r in result["nodes"]]) == (1, [True, True, False])
    assert result["nodes"][2]["problems"][0].startswith("does not answer: no valid feedback 0x132 to 12 setpoint sets")


def test_the_table_names_each_problem_and_the_budget(capsys, drives):
    emulator, options = drives()
    emulator.inject("error_history", 0, code=0x2310)
    assert main(["hw", "check", *options, *SDO_TIMEOUT, "--rate", "1000", "--bitrate", "1000000"]) == 1
    out = capsys.readouterr().out
    assert "node 1: PROBLEM error history 0x1003: 1 entry, newest first: 0x2310 overcurrent" in out
    assert "bus: PROBLEM 1000 Hz: the bus cannot carry it" in out
    assert out.rstrip().endswith("NOT ok: 2 problem(s)")


OPTIONS = ["hw", "check", "--interface", "virtual", "--channel", "unused"]


@pytest.mark.parametrize("argv, message", [
    (["--node-ids", "1,1"], "--node-ids: expected distinct node ids 1..127 separated by commas, got '1,1'"),
    (["--rate", "-5"], "--rate: expected a rate in Hz > 0, got '-5'"),
    (["--vendor-id", "maxonx"], "--vendor-id: expected a vendor-ID 0x00000000..0xFFFFFFFF or 'any', got 'maxonx'"),
])
def test_a_bad_option_is_refused_by_the_parser_exit_2(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_:
        main([*OPTIONS, *argv])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(message)


@pytest.mark.parametrize("argv, message", [
    (["--bitrate", "0"], "avic hw: error: bitrate: the budget needs the bus's bit rate (> 0 bit/s), got 0: pass --bitrate"),
    (["--sdo-timeout", "0"], "avic hw: error: --sdo-timeout must be > 0 and <= 10 s, got 0.0"),
])
def test_a_bad_value_is_one_line_exit_2_before_the_bus_opens(capsys, argv, message):
    assert main([*OPTIONS, *argv]) == 2
    assert capsys.readouterr() == ("", message + "\n")


def test_avic_help_does_not_import_python_can_or_canopen():
    code = ("import sys; from avic_bringup.cli import main\n"
            "try:\n    main(['hw', 'check', '--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('can', 'canopen') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stderr


def test_the_params_file_scaling_is_the_one_the_angles_are_read_with(capsys, drives, tmp_path):
    """A params file over config/servo_bridge.yaml, as run_hw.sh layers them: joint 1 counted the
    other way round and offset by 0.1 rad reads -q + 0.1 from the same increments."""
    emulator, options = drives()
    params = tmp_path / "extra.yaml"
    params.write_text("servo_bridge:\n  ros__parameters:\n    directions: [-1, 1, 1]\n    offsets_rad: [0.1, 0.0, 0.0]\n")
    _, result, _ = check(capsys, options, "--rate", "500", "--params-file", str(params))
    q = float(emulator.arm.plant.q[0])
    assert abs(result["nodes"][0]["position"]["rad"] - (-q + 0.1)) <= INC_RAD
    assert abs(result["nodes"][1]["position"]["rad"] - float(emulator.arm.plant.q[1])) <= INC_RAD


def test_a_params_file_that_cannot_be_read_is_one_line_exit_2(capsys, tmp_path):
    missing = tmp_path / "nowhere.yaml"
    assert main([*OPTIONS, "--params-file", str(missing)]) == 2
    assert capsys.readouterr() == ("", f"avic hw: error: --params-file {missing}: No such file or directory\n")
