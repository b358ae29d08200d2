"""Packaging: setup.py's install_requires and package.xml declare every runtime dependency.

A `pip install .` into an empty venv must give a package that runs (it once lacked numba, mcap,
rclpy, ...): install_requires names the same distributions as requirements.txt, with lower
bounds only, and every third-party module the packages import comes from one of them or from
what they require in turn (checked against this venv's installed metadata).

For `colcon build` on a ROS install, package.xml names every ROS package the code uses and each
Python library with an apt rosdep key; the others are the README's pip step, and its comment
says so.
"""
import ast
import importlib.metadata as md
import os
import re
import shlex
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from test_layout import PACKAGES

ROOT = Path(__file__).resolve().parents[1]


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def install_requires() -> list[Requirement]:
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "INSTALL_REQUIRES"
                                                for t in node.targets):
            return [Requirement(r) for r in ast.literal_eval(node.value)]
    raise AssertionError("setup.py has no INSTALL_REQUIRES list")


def requirements_txt() -> list[Requirement]:
    lines = (ROOT / "requirements.txt").read_text().splitlines()
    return [Requirement(line.split("#")[0].strip()) for line in lines if line.split("#")[0].strip()]


def test_install_requires_names_what_requirements_txt_names():
    declared = {canonical(r.name): r for r in install_requires()}
    pinned = {canonical(r.name): r for r in requirements_txt()}
    assert set(declared) - {"setuptools"} == set(pinned)
    for name, req in pinned.items():
        assert declared[name].extras == req.extras, name
        for spec in declared[name].specifier:
            assert spec.operator == ">=", f"{name}: install_requires holds lower bounds only, got {spec}"
            assert spec.version in req.specifier, f"{name}: {spec} excludes requirements.txt's {req.specifier}"


def third_party_imports() -> set[str]:
    names = set()
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    names.update(alias.name.split(".")[0] for alias in node.names)
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names.add(node.module.split(".")[0])
    return {n for n in names if n not in sys.stdlib_module_names and n not in PACKAGES}


def closure(requirements) -> set[str]:
    """The declared distributions and, per installed metadata, everything they require."""
    seen, todo = set(), [(r, tuple(r.extras)) for r in requirements]
    while todo:
        req, extras = todo.pop()
        name = canonical(req.name)
        if name in seen and not extras:
            continue
        seen.add(name)
        try:
            sub = md.requires(req.name) or []
        except md.PackageNotFoundError:
            continue
        for text in sub:
            child = Requirement(text)
            envs = [{"extra": e} for e in extras] + [{"extra": ""}]
            if child.marker is None or any(child.marker.evaluate(env) for env in envs):
                todo.append((child, tuple(child.extras)))
    return seen


def test_every_imported_module_comes_from_a_declared_distribution():
    provides = md.packages_distributions()
    reachable = closure(install_requires())
    missing = {}
    for module in sorted(third_party_imports()):
        dists = {canonical(d) for d in provides.get(module, [])}
        if not dists:
            pytest.fail(f"{module}: imported by avic but not installed here")
        if not dists & reachable:
            missing[module] = sorted(dists)
    assert not missing, f"imported, but no declared requirement brings them: {missing}"


# --- package.xml: rosdep keys, and the pip step for the rest --------------------------------------

ROSDEP_KEY = {"pyyaml": "python3-yaml", "python-can": "python3-can"}
"""requirements.txt's names whose apt rosdep key is not python3-NAME."""


def exec_depends() -> set[str]:
    return set(re.findall(r"<exec_depend>([^<]+)</exec_depend>", (ROOT / "package.xml").read_text()))


def pip_only_in_package_xml() -> set[str]:
    """The libraries package.xml's comment says come from pip (they have no apt rosdep key)."""
    found = re.search(r"No apt rosdep keys: (.*?) come from pip", (ROOT / "package.xml").read_text(), re.S)
    assert found, "package.xml has no comment naming the libraries that come from pip"
    return {canonical(Requirement(name).name) for name in " ".join(found.group(1).split()).split(", ")}


def readme_pip_step() -> list[Requirement]:
    """The requirements of the README's `pip install` line (the colcon build's pip step)."""
    lines = [line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith("pip install ")]
    assert len(lines) == 1, f"the README should hold one pip install line, holds {len(lines)}"
    return [Requirement(word) for word in shlex.split(lines[0])[2:]]


def ros_packages() -> set[str]:
    """The packages in the ament index of this venv (the ROS wheels) and of AMENT_PREFIX_PATH."""
    prefixes = [sys.prefix, *filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep))]
    return {p.name for prefix in prefixes
            for p in (Path(prefix) / "share" / "ament_index" / "resource_index" / "packages").glob("*")}


def ros_packages_used() -> set[str]:
    """The ROS packages the code imports, or names in an interface type string ('pkg/msg/Type',
    which avic_ros.messages imports by name)."""
    names = set()
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Constant) and isinstance(node.value, str):
                    found = re.fullmatch(r"([a-z][a-z0-9_]*)/(msg|srv|action)/[A-Z]\w*", node.value)
                    if found:
                        names.add(found.group(1))
    return (third_party_imports() | names) & ros_packages()


def test_package_xml_declares_every_ros_package_the_code_uses():
    used = ros_packages_used()
    assert {"rclpy", "lifecycle_msgs", "visualization_msgs"} <= used   # the ament index was found
    assert not used - exec_depends(), f"used, not an exec_depend of package.xml: {sorted(used - exec_depends())}"


def test_each_library_has_a_rosdep_key_or_is_in_the_pip_step():
    """Every requirements.txt library but the ROS wheels: its apt rosdep key in package.xml, or
    (and only then) in package.xml's pip comment and the README's pip line, at the same version."""
    declared, pip_only = exec_depends(), pip_only_in_package_xml()
    libraries = {canonical(r.name): r for r in requirements_txt() if not r.name.startswith("ros-")}
    keyed = {n for n in libraries if ROSDEP_KEY.get(n, f"python3-{n}") in declared}
    assert not keyed & pip_only, f"an apt rosdep key and the pip step both: {sorted(keyed & pip_only)}"
    neither = set(libraries) - keyed - pip_only
    assert not neither and pip_only <= set(libraries), f"neither a rosdep key nor the pip step: {sorted(neither)}"
    step = {canonical(r.name): r for r in readme_pip_step()}
    assert set(step) == pip_only
    for name, req in step.items():
        assert (req.extras, req.specifier) == (libraries[name].extras, libraries[name].specifier), name
