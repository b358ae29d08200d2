"""YAML as avic reads it: the one loader of every YAML file it reads (scenarios, robot.yaml, a
recording's QoS profiles) and of every value a user types (`--set`, `--grid`, `--map-gamma`,
`--map-b`, `--inject`'s values, the nodes' `set` parameter).

Plain scalars resolve as in YAML 1.2's core schema, not as PyYAML's YAML 1.1 does: `1e-2`,
`.5` and `1.` are floats, `-3`, `010` (ten), `0x1F` and `0o17` integers; `4:20` is a string
(YAML 1.1: 260, base 60), as are `1_000`, `yes`, `on` and `2024-01-01`; `true`/`false`,
`null`/`~`/empty as in both. `inf`, `-inf` and `nan` (Python's spelling) are floats beside
YAML's `.inf`, `-.inf` and `.nan`, so that a validator names an infinite value as such. No merge
keys (`<<`), as in YAML 1.2. A mapping that holds a key twice is refused, naming the key and
both lines (YAML 1.1 loaders keep the last value, silently).

Parsed by libyaml where PyYAML has it (~10x faster than its Python parser: a sweep loads one
scenario per point), by the Python parser otherwise; both resolve and construct here.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import yaml

_INT = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
_FLOAT = re.compile(r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
                    r"|[-+]?\.?(?:inf|Inf|INF)|\.?(?:nan|NaN|NAN))$")
_BOOL = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
_NULL = re.compile(r"^(?:~|null|Null|NULL|)$")


class YamlError(ValueError):
    """Text that is not YAML, or a mapping with a key twice. `problem` says what is wrong, `line`
    where (1-based, None if unknown); the message names the source too, on one line."""

    def __init__(self, source: str, problem: str, line: int | None = None):
        where = f", line {line}" if line is not None else ""
        super().__init__(f"{source}{where}: {problem}")
        self.source, self.problem, self.line = source, problem, line


class Loader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """PyYAML's safe loader with YAML 1.2 core scalars and duplicate keys refused (the module's
    docstring)."""

    yaml_implicit_resolvers: dict = {}

    def construct_document(self, node):
        self._refuse_duplicate_keys(node, (), set())
        return super().construct_document(node)

    def _refuse_duplicate_keys(self, node, path: tuple, visited: set) -> None:
        """ConstructorError at the second of two equal keys of a mapping, named by its dotted
        path from the top (`avic.gamma`)."""
        if id(node) in visited:   # an alias met again
            return
        visited.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first = {}
            for key_node, value_node in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    seen = first.setdefault(key, key_node)
                except TypeError:   # an unhashable key: construction refuses it
                    continue
                name = ".".join(map(str, path + (key,)))
                if seen is not key_node:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {name} (first at line {seen.start_mark.line + 1})",
                        key_node.start_mark)
                self._refuse_duplicate_keys(value_node, path + (key,), visited)
        elif isinstance(node, yaml.SequenceNode):
            for index, item in enumerate(node.value):
                self._refuse_duplicate_keys(item, path + (index,), visited)


def _construct_int(loader: Loader, node) -> int:
    text = loader.construct_scalar(node)
    digits = text.lstrip("+-")
    sign = -1 if text.startswith("-") else 1
    base = {"0x": 16, "0o": 8}.get(digits[:2])
    return sign * (int(digits[2:], base) if base else int(digits, 10))


def _construct_float(loader: Loader, node) -> float:
    return float(re.sub(r"^([-+]?)\.(?=[iInN])", r"\1", loader.construct_scalar(node)))


Loader.add_implicit_resolver("tag:yaml.org,2002:bool", _BOOL, list("tTfF"))
Loader.add_implicit_resolver("tag:yaml.org,2002:int", _INT, list("-+0123456789"))
Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT, list("-+0123456789.iInN"))
Loader.add_implicit_resolver("tag:yaml.org,2002:null", _NULL, ["~", "n", "N", ""])
Loader.add_constructor("tag:yaml.org,2002:int", _construct_int)
Loader.add_constructor("tag:yaml.org,2002:float", _construct_float)


def load(text: str, source: str) -> Any:
    """The document in `text` (YamlError naming `source`, e.g. a file or `--set 'k=v'`, if it
    is not YAML or a mapping holds a key twice)."""
    try:
        return yaml.load(text, Loader=Loader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        problem = "; ".join(" ".join(part.split()) for part in (exc.context, exc.problem) if part)
        line = mark.line + 1 if mark is not None and "\n" in text.strip() else None
        raise YamlError(source, problem, line) from None
    except yaml.YAMLError as exc:
        raise YamlError(source, " ".join(str(exc).split())) from None


def read(path: str | os.PathLike) -> Any:
    """The document of the YAML file at `path` (load; the source is the path)."""
    path = Path(path)
    return load(path.read_text(), str(path))
