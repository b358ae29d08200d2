"""avic_control.yaml_loader: YAML 1.2 core scalars (no base 60, 1e-2 a number, strings kept
strings), a duplicate key refused with its dotted name and lines, one-line errors."""
import math

import pytest

from avic_control.yaml_loader import YamlError, load, read


@pytest.mark.parametrize("text, value", [
    ("1e-2", 0.01), (".5", 0.5), ("-3", -3), ("+5", 5), ("1.", 1.0), ("-.5e-3", -0.0005), ("010", 10),
    ("0x1F", 31), ("0o17", 15), ("inf", math.inf), ("-inf", -math.inf), (".inf", math.inf), ("-.Inf", -math.inf),
    ("true", True), ("False", False), ("null", None), ("~", None), ("", None),
    ("4:20", "4:20"), ("1_000", "1_000"), ("yes", "yes"), ("on", "on"), ("2024-01-01", "2024-01-01"),
    ('"1e-2"', "1e-2"), ("crack", "crack"), ("[0.1, 1e-2]", [0.1, 0.01]),
])
def test_scalars_are_yaml_1_2(text, value):
    got = load(text, "--set")
    assert got == value and type(got) is type(value), (text, got)


def test_nan_is_a_float():
    assert math.isnan(load("nan", "x")) and math.isnan(load(".NaN", "x"))


@pytest.mark.parametrize("text, message", [
    ("a: 1\nb:\n  c: 2\n  c: 3\n", "f.yaml, line 4: duplicate key b.c (first at line 3)"),
    ("a: [{p: 1}, {p: 1, p: 2}]\nb: 1\n", "f.yaml, line 1: duplicate key a.1.p (first at line 1)"),
    ("{x: 1, x: 2}", "f.yaml: duplicate key x (first at line 1)"),
    ("1: a\n01: b\n", "f.yaml, line 2: duplicate key 1 (first at line 1)"),
    ('"abc', "f.yaml: while scanning a quoted scalar; found unexpected end of stream"),
])
def test_a_duplicate_key_or_bad_yaml_is_one_line_naming_the_source(text, message):
    with pytest.raises(YamlError) as err:
        load(text, "f.yaml")
    assert str(err.value) == message


def test_read_names_the_file(tmp_path):
    path = tmp_path / "robot.yaml"
    path.write_text("arm:\n  lengths_m: [0.2, 0.2]\n  lengths_m: [0.3, 0.3]\n")
    with pytest.raises(YamlError) as err:
        read(path)
    assert str(err.value) == f"{path}, line 3: duplicate key arm.lengths_m (first at line 2)"
    assert (err.value.problem, err.value.line) == ("duplicate key arm.lengths_m (first at line 2)", 3)
    path.write_text("a: &A {b: 1e-2}\nc: *A\n")          # an alias is no duplicate
    assert read(path) == {"a": {"b": 0.01}, "c": {"b": 0.01}}
