"""The layout rules of docs/architecture.md that import-linter (.importlinter) does not state:
no import hides inside a function except the documented ones, and every pure module is under
the no-ROS contract."""
import ast
import re
import configparser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("avic_control", "avic_ros", "avic_sim", "avic_hw_bridge", "avic_bringup")
NODE_KIT = {"avic_ros.node", "avic_ros.runtime", "avic_ros.messages",
            "avic_ros.composition", "avic_ros.intra_process", "avic_ros.lifecycle", "avic_ros.rclpy_workarounds"}

LOCAL_IMPORTS = {
    ("avic_sim.cli", "avic_sim.pid_tuning"): "scipy.optimize (~0.4 s) for `avic tune-pid` only",
    ("avic_sim.cli", "avic_sim.nodes.replayer"): "rclpy, once `avic replay` has set the ROS environment",
    ("avic_sim.cli", "avic_sim.sweep"): "dask.distributed and pyarrow (~0.6 s) for `avic sweep` only",
    ("avic_sim.cli", "avic_sim.stability_map"): "the same (it runs a sweep), for `avic stability --map` only",
    ("avic_control.aot", "avic_control.build"): "after jit.start_build(): kernels decorated to record types",
    ("avic_control.aot", "avic_control.loop"): "after jit.start_build(): kernels decorated to record types",
    ("avic_control.aot", "avic_control.scenario"): "after jit.start_build(): kernels decorated to record types",
    ("avic_control.aot", "numpy"): "~0.1 s, only when the build is not current (bootstrap.sh asks at each start)",
    ("avic_control.aot", "numba.core"): "~0.3 s, only when the build is not current (bootstrap.sh asks at each start)",
    ("avic_control.aot", "numba.pycc"): "~0.3 s, only when the build is not current (bootstrap.sh asks at each start)",
    ("avic_control.jit", "numpy"): "~0.1 s, not for bootstrap.sh's check of the build at each start",
    ("avic_control.jit", "numba"): "~0.3 s, only in jit mode or for a call the ahead-of-time build does not serve",
    ("avic_hw_bridge.commissioning.check", "avic_hw_bridge.commissioning"): "canopen (budget, probe), once `avic hw check` runs",
    ("avic_hw_bridge.commissioning.bus", "avic_hw_bridge.hardware"): "python-can and the bridge, once `avic hw` opens the bus",
    ("avic_hw_bridge.commissioning.bus", "canopen"): "~0.2 s with python-can, once `avic hw` opens the bus",
    ("avic_hw_bridge.commissioning.bus", "canopen.profiles.p402"): "the same",
    ("avic_hw_bridge.commissioning.bus", "avic_hw_bridge.drives.epos4"): "canopen, once `avic hw` opens the bus",
    ("avic_hw_bridge.commissioning.calibrate", "canopen.sdo"): "its SDO errors, once `avic hw calibrate` reads the drives",
    ("avic_sim.figures", "matplotlib"): "~0.4 s, only when figures are drawn",
    ("avic_sim.figures", "matplotlib.pyplot"): "~0.4 s, only when figures are drawn",
    ("avic_sim.paper_figures", "matplotlib.patches"): "with matplotlib (~0.4 s), only when Fig. 2 is drawn",
}
"""The function-local imports allowed, each with its reason (docs/architecture.md)."""


def modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            yield name.removesuffix(".__init__"), path


def test_no_import_hides_in_a_function_except_the_documented_ones():
    found = set()
    for name, path in modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)) and node.col_offset > 0:
                targets = [node.module] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
                found |= {(name, t) for t in targets}
    assert found - LOCAL_IMPORTS.keys() == set(), "import at module level, or document it in LOCAL_IMPORTS"
    assert LOCAL_IMPORTS.keys() - found == set(), "documented but gone: drop it from LOCAL_IMPORTS"


def test_every_pure_module_is_under_the_no_ros_contract():
    config = configparser.ConfigParser(inline_comment_prefixes=(";",))
    config.read(ROOT / ".importlinter")
    pure = set(config["importlinter:contract:pure"]["source_modules"].split())
    expected = {name for name, path in modules()
                if path.name != "__init__.py" and ".nodes." not in name and name not in NODE_KIT
                and not name.startswith("avic_bringup.")}
    assert pure == expected


def test_readme_what_is_where_names_every_module():
    readme = (ROOT / "README.md").read_text()
    start = readme.index("## What is where")
    table = readme[start:readme.index("\n## ", start)]
    missing = [name for name, path in modules() if path.name != "__init__.py" and f"`{path.stem}" not in table
               and f" {path.stem}" not in table]
    assert not missing, "README 'What is where' does not name these modules"


def table_rows(text: str, start: str) -> list[list[str]]:
    """The cells of the markdown table right after the heading `start`."""
    section = text[text.index(start):].split("\n\n")
    table = next(part for part in section[1:] if part.startswith("|"))
    return [[c.strip() for c in line.strip("|").split("|")] for line in table.splitlines()[2:]]


def test_readme_what_is_where_rows_are_the_trees_packages_and_folders():
    rows = table_rows((ROOT / "README.md").read_text(), "## What is where")
    paths = [row[0].strip("`") for row in rows]
    assert [p.rstrip("/") for p in paths if p.startswith("avic_")] == list(PACKAGES)
    assert all((ROOT / p).is_dir() for p in paths), [p for p in paths if not (ROOT / p).is_dir()]


def test_architecture_names_each_local_import_and_each_package_in_its_picture():
    text = (ROOT / "docs" / "architecture.md").read_text()
    documented = set()
    for where, what, _ in table_rows(text, "## Imports inside functions"):
        module = where.strip("`").removesuffix(".py").replace("/", ".")
        documented |= {(module, t.strip(" `")) for t in what.split(",")}
    assert documented == LOCAL_IMPORTS.keys()
    picture = text[text.index("```"):text.index("```", text.index("```") + 3)]
    assert all(package in picture for package in PACKAGES)


def test_architecture_names_the_node_kits_rclpy_modules():
    text = (ROOT / "docs" / "architecture.md").read_text()
    part = text[text.index("node kit's rclpy part"):text.index("the nodes and the bringup level")]
    named = {m.replace("/", ".") for m in re.findall(r"`(avic_ros/\w+)\.py`", part)}
    assert named == NODE_KIT
