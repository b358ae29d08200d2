"""Scenario loading: the four shipped cases of sec. 4, validation messages, overrides, nR arms."""
import copy
import math
import shutil

import numpy as np
import pytest
import yaml

from avic_control.scenario import (MAX_STEPS, ScenarioError, build_arm, build_environment, config_dir,
                                   list_scenarios, load_scenario, parse_overrides, rate_override)

# name: (switch times, k_e (N/m), initial AVIC B) from sec. 4.1-4.4
PAPER = {
    "flat": ([0.0, 3.5, 7.0], [10000.0, 8000.0, 6000.0], [260.0, 260.0]),
    "slope": ([0.0, 3.5, 7.0], [8000.0, 7000.0, 6000.0], [250.0, 240.0]),
    "crack": ([0.0, 4.0, 6.0], [7000.0, 6000.0, 5000.0], [310.0, 310.0]),
    "burr": ([0.0, 4.0, 6.0], [7000.0, 6000.0, 5000.0], [290.0, 280.0]),
}


def test_the_four_paper_scenarios_are_shipped():
    listed = list_scenarios()
    assert [name for name, _ in listed] == sorted(PAPER)
    assert all(description for _, description in listed)


@pytest.mark.parametrize("name", sorted(PAPER))
def test_shipped_scenario_loads_with_the_paper_parameters(name):
    sc = load_scenario(name)
    times, k_e, b = PAPER[name]
    assert sc.name == name and sc.source == config_dir() / "scenarios" / f"{name}.yaml"
    assert sc.duration_s == 10.0 and sc.period_s == 0.001
    assert list(sc.stiffness_times) == times and list(sc.stiffness_values) == k_e
    assert sc.stiffness.switch_times == tuple(times[1:])
    np.testing.assert_array_equal(sc.avic["M"], [1.0, 1.0])
    np.testing.assert_array_equal(sc.avic["B"], b)
    np.testing.assert_array_equal(sc.classical["M"], [1.0, 1.0])
    np.testing.assert_array_equal(sc.classical["B"], [200.0, 200.0])
    np.testing.assert_array_equal(sc.classical["K"], [40.0, 0.0])
    assert sc.classical["k_e_nominal"] == k_e[0]
    assert sc.force == {"desired_N": 20.0, "contact_threshold_N": 1.0}
    assert sc.avic["delta_x_e_m"] == 0.002
    np.testing.assert_array_equal(sc.avic["K_free"], [40.0, 40.0])
    assert sc.ik == {"kappa_m": 0.05, "lambda_max_m": 0.03, "k1": 0.5, "mu": 0.0}
    sensor = sc.sensor
    assert (sensor["seed"], sensor["rated_force_N"], sensor["cutoff_hz"]) == (1, 660.0, 200.0)
    # Sec. 4: the tool starts in contact, on the surface; the IK seed is near the start point.
    env = build_environment(sc)
    assert env.surface.penetration(sc.trajectory["start_m"]) == pytest.approx(0.0, abs=1e-12)
    arm = build_arm(sc)
    assert arm.n == 3
    assert np.linalg.norm(arm.fk(sc.trajectory["q_seed_rad"]) - sc.trajectory["start_m"]) < 0.05
    # The path stays on the surface line (flat geometry away from the crack/burr).
    assert sc.trajectory["velocity_m_s"] @ env.surface.normal == pytest.approx(0.0, abs=1e-15)
    assert sc.raw["avic"]["B"] == b  # the merged dict as written, for recording


def test_wall_geometry_follows_table_1():
    sc = load_scenario("flat")
    np.testing.assert_array_equal(sc.surface["origin_m"], [0.165, 0.17])
    np.testing.assert_array_equal(sc.surface["normal"], [1.0, 0.0])
    end = sc.trajectory["start_m"] + sc.duration_s * sc.trajectory["velocity_m_s"]
    assert end[1] == pytest.approx(-0.33)  # Table 1 ends at y = -32.3 cm
    np.testing.assert_allclose(build_arm(sc).fk([-0.85, 2.16, 0.39]), [0.1607, 0.1800], atol=1e-4)


def test_crack_is_crossed_between_1_and_2_4_s():
    sc = load_scenario("crack")
    surf = build_environment(sc).surface
    assert (surf.s_start, surf.s_end, surf.step) == (-0.12, -0.05, 0.03)

    def s_at(t):
        p = sc.trajectory["start_m"] + t * sc.trajectory["velocity_m_s"]
        return (p - surf.origin) @ surf.tangent

    assert s_at(1.0) == pytest.approx(surf.s_end)
    assert s_at(2.4) == pytest.approx(surf.s_start)
    # In the groove the surface is 0.03 m deeper: x = 0.195 m is its floor (Table 1: 19.4-19.5 cm).
    assert surf.penetration([0.195, 0.08]) == pytest.approx(0.0, abs=1e-12)
    assert load_scenario("burr").surface["height_m"] == 0.005


def test_slope_normal_is_normalised_and_path_follows_the_paper():
    sc = load_scenario("slope")
    np.testing.assert_allclose(sc.surface["normal"], np.array([1.0, -1.0]) / math.sqrt(2.0))
    for t in (0.0, 4.0, 10.0):  # x = y = 15 + 0.75 t cm
        p = sc.trajectory["start_m"] + t * sc.trajectory["velocity_m_s"]
        np.testing.assert_allclose(p, [0.15 + 0.0075 * t] * 2)


def user_yaml(tmp_path, edit, name="user.yaml"):
    """A user scenario: flat.yaml's content (without the merged robot) changed by edit(dict)."""
    data = copy.deepcopy(load_scenario("flat").raw)
    del data["robot"]
    edit(data)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_user_file_loads_by_path_and_normalises_the_normal(tmp_path):
    path = user_yaml(tmp_path, lambda d: d["surface"].update(normal=[2.0, 0.0]))
    sc = load_scenario(path)
    assert sc.name == "user" and sc.source == path
    np.testing.assert_array_equal(sc.surface["normal"], [1.0, 0.0])
    assert load_scenario(str(path)).name == "user"


def _set(key, value):
    def edit(d):
        node = d
        parts = key.split(".")
        for part in parts[:-1]:
            node = node[part]
        node[parts[-1]] = value
    return edit


@pytest.mark.parametrize("key, value, message", [
    ("avic.B", [250.0], "expected 2 values"),
    ("classical.K", [40.0, 0.0, 0.0], "expected 2 values"),
    ("trajectory.q_seed_rad", [0.1, 0.2], "expected 3 values"),
    ("trajectory.start_m", [0.1], "expected 2 values"),
    ("sensor.bias", [0.0, 0.0], "expected 6 values"),
    ("stiffness.k_e_N_m", [10000.0, -8000.0, 6000.0], "must be > 0"),
    ("stiffness.times_s", [0.5, 3.5, 7.0], "must start at 0"),
    ("duration_s", 0.0, "must be > 0"),
    ("duration_s", -1.0, "must be > 0"),
    ("surface.profile", "wavy", "unknown profile"),
    ("surface.normal", [0.0, 0.0], "non-zero"),
    ("surface.depth_m", 0.01, "not used by a flat surface"),
    ("force.desired_N", 0.0, "must be > 0"),
    ("force.desired_N", -5.0, "must be > 0"),
    ("avic.gamma", [-0.1, 0.1], "must be >= 0"),
    ("avic.delta_x_e_m", 0.0, "must be > 0"),
    ("ik.k1", 1.5, "must be <= 1"),
    ("sensor.cutoff_hz", 600.0, "Nyquist"),
    ("sensor.seed", 1.5, "integer"),
    ("avic.dampin", 1.0, "unknown key"),
    # A quoted number is a string: refused like "twenty", for scalars, vectors and broadcasts.
    ("force.desired_N", "20", "expected a number, got '20'"),
    ("duration_s", "10", "expected a number, got '10'"),
    ("avic.B", ["260", "260"], "expected 2 numbers"),
    ("avic.gamma", "0.05", "expected 2 numbers"),
    ("stiffness.times_s", [0.0, "3.5", 7.0], "expected 3 numbers"),
    ("sensor.bias", [0.0] * 5 + ["0"], "expected 6 numbers"),
    ("ik.k1", True, "expected a number, got True"),
])
def test_invalid_file_names_file_and_key(tmp_path, key, value, message):
    path = user_yaml(tmp_path, _set(key, value), name="bad.yaml")
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    text = str(err.value)
    assert str(path) in text and key in text and message in text


def test_missing_section_and_unknown_top_level_key(tmp_path):
    path = user_yaml(tmp_path, lambda d: d.pop("ik"), name="noik.yaml")
    with pytest.raises(ScenarioError, match=r"noik\.yaml: missing key\(s\) ik"):
        load_scenario(path)
    path = user_yaml(tmp_path, lambda d: d.update(sensr={}), name="typo.yaml")
    with pytest.raises(ScenarioError, match=r"typo\.yaml: unknown key\(s\) sensr"):
        load_scenario(path)


def test_robot_section_keys_must_exist_in_robot_yaml(tmp_path):
    path = user_yaml(tmp_path, lambda d: d.update(robot={"arm": {"lenghts_m": [0.2, 0.2, 0.2]}}))
    with pytest.raises(ScenarioError, match=r"user\.yaml: unknown key robot\.arm\.lenghts_m"):
        load_scenario(path)


def test_overrides_apply_before_validation():
    sc = load_scenario("flat", parse_overrides([
        "avic.gamma=[0.1,0.1]", "duration_s=5", "robot.arm.masses_kg=[0.3, 0.3, 0.3]",
        "avic.B=300"]))
    np.testing.assert_array_equal(sc.avic["gamma"], [0.1, 0.1])
    np.testing.assert_array_equal(sc.avic["B"], [300.0, 300.0])  # scalar gain: both task axes
    assert sc.duration_s == 5.0
    np.testing.assert_array_equal(build_arm(sc).masses, [0.3, 0.3, 0.3])
    assert sc.raw["avic"]["gamma"] == [0.1, 0.1]
    assert load_scenario("flat").duration_s == 10.0  # the file is untouched


def test_override_can_switch_the_profile():
    sc = load_scenario("flat", {"surface.profile": "burr", "surface.s_start_m": -0.1,
                                "surface.s_end_m": -0.05, "surface.height_m": 0.002})
    assert build_environment(sc).surface.offset(-0.07) == -0.002


@pytest.mark.parametrize("key", ["avic.gama", "gamma", "avic.gamma.x", "robot.servo.kpp",
                                 "scenario.duration_s"])
def test_unknown_override_key_is_refused(key):
    with pytest.raises(ScenarioError, match=f"flat.yaml: unknown override key '{key}'"):
        load_scenario("flat", {key: 1.0})


def test_invalid_override_value_is_reported_with_the_key():
    with pytest.raises(ScenarioError, match=r"avic\.B: every entry must be > 0"):
        load_scenario("flat", {"avic.B": [-1.0, 260.0]})


@pytest.mark.parametrize("override, key", [
    ('force.desired_N="20"', "force.desired_N"),
    ('robot.motor.resistance_ohm="0.317"', "robot.motor.resistance_ohm"),
    ('robot.servo.kp=[611.1, "593.7", 626.9]', "robot.servo.kp"),
    ('robot.arm.joint_limits_rad=[[-2.8, 2.8], [-2.8, "2.8"], [-2.8, 2.8]]', "robot.arm.joint_limits_rad"),
])
def test_a_string_where_a_number_belongs_is_refused_naming_the_key(override, key):
    with pytest.raises(ScenarioError, match=rf"flat\.yaml: {key}: expected .*numbers?, got .*'"):
        load_scenario("flat", parse_overrides([override]))


def test_parse_overrides_needs_key_equals_value():
    parsed = parse_overrides(["ik.k1=0.3", "surface.profile=crack"])
    assert parsed == {"ik.k1": 0.3, "surface.profile": "crack"}
    with pytest.raises(ScenarioError, match="KEY=VALUE"):
        parse_overrides(["avic.gamma"])
    with pytest.raises(ScenarioError, match=r"--set 'avic\.B=\[1,': the value is not YAML"):
        parse_overrides(["avic.B=[1,"])


def test_set_values_are_numbers_as_typed_and_no_base_60():
    """The CLI's --set and the nodes' `set` (parse_overrides): YAML 1.1 read 1e-2 as a string and
    4:20 as 260 (base 60)."""
    parsed = parse_overrides(["avic.gamma=[1e-2, .5e-1]", "force.desired_N=2e1", "surface.origin_m=[-3, 0.5]",
                              "force.contact_threshold_N=4:20", "description=inf"])
    assert parsed == {"avic.gamma": [0.01, 0.05], "force.desired_N": 20.0, "surface.origin_m": [-3, 0.5],
                      "force.contact_threshold_N": "4:20", "description": float("inf")}
    sc = load_scenario("flat", {k: parsed[k] for k in ("avic.gamma", "force.desired_N")})
    np.testing.assert_array_equal(sc.avic["gamma"], [0.01, 0.05])
    with pytest.raises(ScenarioError) as err:
        load_scenario("flat", parse_overrides(["force.contact_threshold_N=4:20"]))
    assert str(err.value).endswith("flat.yaml: force.contact_threshold_N: expected a number, got '4:20'")
    with pytest.raises(ScenarioError) as err:
        load_scenario("flat", parse_overrides(["force.desired_N=inf"]))
    assert str(err.value).endswith("flat.yaml: force.desired_N: must be finite, got inf")
    with pytest.raises(ScenarioError) as err:
        parse_overrides(["avic.gamma={x: 1, x: 2}"])
    assert str(err.value) == "--set 'avic.gamma={x: 1, x: 2}': the value is not YAML: duplicate key x (first at line 1)"


def test_a_scenario_file_reads_1e_2_as_a_number_and_refuses_a_duplicate_key(tmp_path):
    text = (config_dir() / "scenarios" / "flat.yaml").read_text()
    path = tmp_path / "user.yaml"
    path.write_text(text.replace("delta_x_e_m: 0.002 ", "delta_x_e_m: 2e-3 "))
    assert load_scenario(path).avic["delta_x_e_m"] == 0.002 and "2e-3" in path.read_text()
    lines = text.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("  gamma:"))
    path.write_text("\n".join(lines[:at + 1] + ["  gamma: [0.2, 0.2]"] + lines[at + 1:]) + "\n")
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(err.value) == f"{path}, line {at + 2}: invalid YAML: duplicate key avic.gamma (first at line {at + 1})"


def test_a_4r_user_scenario_loads(tmp_path):
    defaults = load_scenario("flat").robot

    def four_links(d):
        robot = {"arm": {"lengths_m": [0.2, 0.15, 0.15, 0.1], "masses_kg": [0.25] * 4,
                         "joint_limits_rad": [[-3.0, 3.0]] * 4}}
        for section in ("friction", "servo"):  # per-joint lists of robot.yaml, extended to 4
            robot[section] = {k: v + v[-1:] for k, v in (defaults.get(section) or {}).items()
                              if isinstance(v, list)}
        d["robot"] = robot
        d["trajectory"]["q_seed_rad"] = [-0.9, 1.6, 0.8, 0.4]

    sc = load_scenario(user_yaml(tmp_path, four_links, name="four.yaml"))
    arm = build_arm(sc)
    assert arm.n == 4 and sc.trajectory["q_seed_rad"].shape == (4,)
    np.testing.assert_array_equal(arm.lengths, [0.2, 0.15, 0.15, 0.1])


def test_4r_arm_with_a_3r_seed_is_refused(tmp_path):
    def four_links(d):
        d["robot"] = {"arm": {"lengths_m": [0.2, 0.15, 0.15, 0.1], "masses_kg": [0.25] * 4,
                              "joint_limits_rad": [[-3.0, 3.0]] * 4}}
    with pytest.raises(ScenarioError, match=r"bad4\.yaml: robot\.(friction|servo)\..*4R arm"):
        load_scenario(user_yaml(tmp_path, four_links, name="bad4.yaml"))


def test_config_dir_from_the_environment(tmp_path, monkeypatch):
    shutil.copy(config_dir() / "robot.yaml", tmp_path / "robot.yaml")
    (tmp_path / "scenarios").mkdir()
    shutil.copy(config_dir() / "scenarios" / "slope.yaml", tmp_path / "scenarios" / "mine.yaml")
    monkeypatch.setenv("AVIC_CONFIG_DIR", str(tmp_path))
    assert config_dir() == tmp_path
    assert [name for name, _ in list_scenarios()] == ["mine"]
    assert load_scenario("mine").stiffness_values == (8000.0, 7000.0, 6000.0)
    with pytest.raises(ScenarioError, match="unknown scenario 'flat'; available: mine"):
        load_scenario("flat")


def test_config_dir_defaults_to_the_repo_config(monkeypatch):
    monkeypatch.delenv("AVIC_CONFIG_DIR", raising=False)
    assert (config_dir() / "scenarios" / "flat.yaml").is_file()


def _reach_end(start, velocity, normal, depth, reach=0.221 + 0.156 + 0.197):
    """Hand solution of |start + depth n + v t| = reach for t (the larger root)."""
    p = np.asarray(start) + depth * np.asarray(normal) / np.linalg.norm(normal)
    v = np.asarray(velocity)
    a, b, c = v @ v, p @ v, p @ p - reach ** 2
    return (-b + math.sqrt(b * b - a * c)) / a


@pytest.mark.parametrize("name, depth", [
    ("flat", 20 / 6000),              # f_d over the softest k_e
    ("crack", 0.03 + 20 / 5000),      # plus the groove's depth, taken all along (conservative)
    ("burr", 20 / 5000),              # the burr only makes the tool shallower
    ("slope", 20 / 6000),
])
def test_max_duration_is_where_the_contact_point_leaves_the_reach(name, depth):
    sc = load_scenario(name)
    tr = sc.trajectory
    assert sc.max_duration_s == pytest.approx(_reach_end(tr["start_m"], tr["velocity_m_s"],
                                                         sc.surface["normal"], depth), rel=1e-12)
    assert sc.max_duration_s > sc.duration_s


def test_max_durations_of_the_shipped_scenarios():
    ends = {name: round(load_scenario(name).max_duration_s, 3) for name in PAPER}
    assert ends == {"flat": 14.375, "slope": 34.116, "crack": 14.168, "burr": 14.371}


def test_run_duration_zero_is_the_scenario_duration_and_the_rest_is_bounded():
    sc = load_scenario("flat")
    assert sc.run_duration(None) == sc.run_duration(0) == 10.0 and sc.run_duration(12.5) == 12.5
    for bad, message in ((math.inf, "finite"), (math.nan, "finite"), (-1.0, "> 0 \\(0: the scenario's "
                         "duration_s, 10 s\\)"), (14.38, "past flat's longest meaningful run, 14.375 s")):
        with pytest.raises(ValueError, match=message):
            sc.run_duration(bad)


def test_a_standing_path_is_bounded_by_the_step_cap():
    sc = load_scenario("flat", {"trajectory.velocity_m_s": [0.0, 0.0]})
    assert sc.max_duration_s == pytest.approx((MAX_STEPS - 1) * 0.001)
    with pytest.raises(ValueError, match="1,000,000 steps of 0.001 s, the most a run may have"):
        sc.run_duration(1e9)


@pytest.mark.parametrize("override, message", [
    ({"duration_s": 30.0}, r"duration_s: 30 s is past flat's longest meaningful run, 14\.375 s"),
    ({"stiffness.times_s": [0.0, 3.5, 20.0]}, r"stiffness\.times_s: switch\(es\) at \[20\.0\] s come after"),
    ({"trajectory.start_m": [0.6, 0.17]}, r"duration_s: 10 s is past flat's longest meaningful run, 0\.000 s"),
])
def test_a_scenario_longer_than_its_path_is_refused(override, message):
    with pytest.raises(ScenarioError, match=message):
        load_scenario("flat", override)


def test_a_rate_is_the_override_of_its_whole_ns_period_and_refused_otherwise():
    assert [rate_override(r)["control_period_s"] for r in (1000, 500.0, 250, 200, 2000)] == \
        [0.001, 0.002, 0.004, 0.005, 0.0005]
    assert load_scenario("flat", rate_override(500)).period_ns == 2_000_000
    with pytest.raises(ScenarioError, match=r"rate 300 Hz: its period 3,333,333.333 ns is not a whole number of ns"):
        rate_override(300)
    for bad in (0, -1.0, float("nan"), float("inf"), "1000"):
        with pytest.raises(ScenarioError, match="expected a rate > 0 Hz"):
            rate_override(bad)
    with pytest.raises(ScenarioError, match="sensor.cutoff_hz: must be below the Nyquist frequency 125 Hz"):
        load_scenario("flat", rate_override(250))      # flat's F/T filter is at 200 Hz
    assert load_scenario("flat", {"sensor.cutoff_hz": 100.0, **rate_override(250)}).period_s == 0.004
