"""Packaging: setup.py's install_requires declares every runtime dependency.

A `pip install .` into an empty venv must give a package that runs (it once lacked numba, mcap,
rclpy, ...): install_requires names the same distributions as requirements.txt, with lower
bounds only, and every third-party module the packages import comes from one of them or from
what they require in turn (checked against this venv's installed metadata).
"""
import ast
import importlib.metadata as md
import re
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("avic_control", "avic_ros", "avic_sim", "avic_hw_bridge", "avic_bringup")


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
