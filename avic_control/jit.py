"""The one decorator of the compiled kernels (numba, nopython mode), and where their machine
code comes from.

What is compiled is the arithmetic of each piece of the control step, one kernel per piece:
the plant's physics substeps (plant.robot.integrate, 10 per control period), the simulated
F/T sensor (plant.sensor.sensor_sample), the F/T chain (ft_processing.filter_step), the
outer loops (impedance.pbic_step, avic_step) and the IK (redundancy.clik_step, with
robot_model's chain sums, Gram matrix and manipulability gradient). As numpy calls on 2- and
3-vectors, each piece costs several times its arithmetic in per-call overhead. The classes
around them (validation, state, flags, dropout and hold logic) stay plain Python, and the same
kernels serve the batch simulator, the ROS nodes and the tests (one code path: a lockstep run
equals the batch). The batch runs many steps in one call, loop.run_steps, which calls these
same kernels in the nodes' order (test_loop: bit for bit equal to stepping the pieces). A
kernel's docstring holds its equations; the tests check each kernel against a reference
written the plain way (numpy matrix forms, scipy's sosfilt).

Compiler options, each on purpose:
- no fastmath: IEEE arithmetic, no reassociation or FMA contraction, so the kernels compute
  the same equations as the numpy forms to rounding (and are deterministic run to run).
- error_model="numpy": a division by zero gives inf/nan as numpy does, not an exception.

Where the machine code comes from, chosen once per process:
- ahead of time (the default): `python -m avic_control.aot` (scripts/bootstrap.sh runs it; a
  process that finds no current build runs it itself at the first kernel call, saying so on
  stderr before and how long it took after) compiles every kernel with numba's AOT compiler,
  with the options above, for the argument types the pieces pass, into one extension module
  beside this file (or, where the package directory is read-only, in
  ~/.cache/avic/kernels/<fingerprint>/). A process loads it in a millisecond and never imports
  numba. Each kernel is then a small function that checks its arguments' types against those
  compiled (numba.typeof's types: dtype, dimensions, layout, writeable) and calls the machine
  code; other types go to numba's JIT, as numba's dispatcher would compile them. The build is
  current while its fingerprint (every avic_control module with a kernel, numpy's and
  Python's versions) matches.
- AVIC_KERNELS=jit: numba's JIT dispatchers with cache=True only, compiled at the first call
  into __pycache__ (or numba's user cache dir), e.g. while editing a kernel: an edit then
  recompiles only what it touches.
- NUMBA_DISABLE_JIT=1: the same functions as plain Python (slow; for debugging).
"""
from __future__ import annotations

import contextlib
import copy
import fcntl
import importlib.machinery
import importlib.util
import inspect
import json
import os
import subprocess
import sys
import threading
import time
import types
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
"""The avic_control package directory: the kernels' sources, and the build's home if writable."""

MODULE = "_avic_kernels"
"""The extension module's name (its file: MODULE + the interpreter's extension suffix)."""

FORMAT = 1
"""The build's layout (manifest and export naming); part of the fingerprint."""

def _mode() -> str:
    if os.environ.get("NUMBA_DISABLE_JIT", "0").strip() not in ("", "0"):
        return "python"
    mode = os.environ.get("AVIC_KERNELS", "aot") or "aot"
    if mode not in ("aot", "jit"):
        sys.stderr.write(f"avic: AVIC_KERNELS={mode!r} is not a kernel mode: use aot (the default) or jit\n")
        raise SystemExit(2)
    return mode


MODE = _mode()
"""aot, jit or python (the module docstring); "build" while avic_control.aot records types."""


@dataclass
class Kernel:
    """One decorated function: its Python source function, the callable that stands for it in
    its module (front, whose .signatures lists what it serves), the front's globals (namespace:
    _impl, its implementation), the argument types recorded in build mode (seen) and numba's
    dispatcher once a call needs the JIT."""

    py_func: types.FunctionType
    front: types.FunctionType | None = None
    namespace: dict = field(default_factory=dict)
    seen: set = field(default_factory=set)
    dispatcher: object = None

    @property
    def name(self) -> str:
        return f"{self.py_func.__module__}.{self.py_func.__qualname__}"

    @property
    def params(self) -> str:
        code = self.py_func.__code__
        return ", ".join(code.co_varnames[:code.co_argcount])


KERNELS: dict[str, Kernel] = {}
"""Every kernel decorated in this process, by module.qualname."""
_BY_FRONT: dict[int, Kernel] = {}
_LOCK = threading.RLock()
_depth = [0]


def kernel(func):
    """The kernel decorator (the module docstring): in aot mode a function checking its
    arguments and calling the compiled code, in jit mode njit(cache=True,
    error_model="numpy")(func), with NUMBA_DISABLE_JIT=1 func itself."""
    if MODE == "python":
        return func
    if MODE == "jit":
        from numba import njit
        return njit(cache=True, error_model="numpy")(func)
    code = func.__code__
    if code.co_flags & (inspect.CO_VARARGS | inspect.CO_VARKEYWORDS) or code.co_kwonlyargcount:
        raise TypeError(f"kernel {func.__qualname__}: positional parameters only")
    record = Kernel(func)
    exec(f"def {func.__name__}({record.params}):\n    return _impl({record.params})\n", record.namespace)
    front = record.namespace[func.__name__]
    front.__defaults__ = func.__defaults__
    for attr in ("__module__", "__qualname__", "__doc__"):
        setattr(front, attr, getattr(func, attr))
    front.__wrapped__ = front.py_func = func
    front.signatures = []
    record.front = front
    KERNELS[record.name] = record
    _BY_FRONT[id(front)] = record
    if MODE == "build":
        record.namespace["_impl"] = _tracer(record)
    elif _state:
        _bind(record)
    else:
        record.namespace["_impl"] = _loader(record)
    return front


def warm_up(piece, method: str, *args) -> None:
    """piece.method(*args) on a deep copy of piece: its kernels are loaded (or compiled) now, for
    the argument types of a real call, and not at the first message of a node that must answer
    within a control period (bench/RESULTS.md, "Start-up stalls of a free-run run")."""
    getattr(copy.deepcopy(piece), method)(*args)


# --- numba's JIT, for what the ahead-of-time build does not serve -----------------------------
def jit_dispatcher(record: Kernel, cache: bool = True):
    """numba's dispatcher of a kernel, its globals rebound so that the kernels it calls are
    dispatchers too (numba compiles those calls; it cannot call a front)."""
    with _LOCK:
        if record.dispatcher is None:
            from numba import njit
            func = record.py_func
            env = dict(func.__globals__)
            for name in func.__code__.co_names:
                callee = _BY_FRONT.get(id(env.get(name)))
                if callee is not None and callee is not record and callee.front is env[name]:
                    env[name] = jit_dispatcher(callee, cache)
            rebound = types.FunctionType(func.__code__, env, func.__name__, func.__defaults__, func.__closure__)
            rebound.__qualname__, rebound.__module__, rebound.__doc__ = func.__qualname__, func.__module__, func.__doc__
            record.dispatcher = njit(cache=cache, error_model="numpy")(rebound)
        return record.dispatcher


def _jit_call(record: Kernel):
    def call(*args):
        dispatcher = jit_dispatcher(record)
        out = dispatcher(*args)
        known = set(map(str, record.front.signatures))
        record.front.signatures.extend(s for s in dispatcher.signatures if str(s) not in known)
        return out
    return call


# --- recording the argument types (avic_control.aot) --------------------------------------------
def start_build() -> None:
    """Kernels decorated from now on record the numba types of their outermost calls (run as plain
    Python), for avic_control.aot; before any kernel module is imported."""
    global MODE
    if KERNELS:
        raise RuntimeError("start_build() after kernels were decorated: " + ", ".join(KERNELS))
    MODE = "build"


def _tracer(record: Kernel):
    def trace(*args):
        if _depth[0] == 0:
            from numba import typeof
            record.seen.add(tuple(typeof(a) for a in args))
        _depth[0] += 1
        try:
            return record.py_func(*args)
        finally:
            _depth[0] -= 1
    return trace


# --- the ahead-of-time build --------------------------------------------------------------------
def fingerprint() -> str:
    """What a build must match to be current: a CRC-32 and the size of the sources of every
    avic_control module with a kernel (and of this module and the builder), numpy's version file
    and Python's version (a change detector: zlib is imported already, hashlib's OpenSSL is not;
    numpy is not imported, so that bootstrap.sh's check at each start stays quick)."""
    numpy_version = Path(importlib.util.find_spec("numpy").origin).with_name("version.py").read_bytes()
    crc, size = zlib.crc32(f"{FORMAT}|{sys.version}|".encode() + numpy_version), 0
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_bytes()
        if b"@kernel" in text or path.name in ("jit.py", "aot.py"):
            crc = zlib.crc32(path.relative_to(PACKAGE).as_posix().encode() + b"\0" + text, crc)
            size += len(text)
    return f"{crc:08x}{size:08x}"


def build_dirs(fp: str) -> tuple[Path, Path]:
    """Where a build is looked for, in order: the package directory, then the user cache's."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "avic" / "kernels" / fp
    return PACKAGE, cache


def default_build_dir(fp: str) -> Path:
    """The package directory where it is writable, else the user cache's."""
    package, cache = build_dirs(fp)
    return package if os.access(package, os.W_OK) else cache


def extension_path(directory: Path) -> Path:
    return directory / (MODULE + importlib.machinery.EXTENSION_SUFFIXES[0])


def manifest_path(directory: Path) -> Path:
    return directory / (MODULE + ".json")


def current_build(directory: Path, fp: str) -> dict | None:
    """The manifest of the build in `directory` if its fingerprint is fp (one that records a
    failed build included), else None."""
    try:
        manifest = json.loads(manifest_path(directory).read_text())
    except (OSError, ValueError):
        return None
    return manifest if manifest.get("fingerprint") == fp else None


_state: dict = {}
"""The process's build, once looked up: {"exports": {kernel name: [[export, spec, sig], ...]},
"module": the extension module or None}."""


def _loader(record: Kernel):
    def load_then_call(*args):
        _ensure_loaded()
        return record.namespace["_impl"](*args)
    return load_then_call


def _ensure_loaded() -> None:
    with _LOCK:
        if _state:
            return
        fp = fingerprint()
        manifest, directory = None, None
        for directory in build_dirs(fp):
            manifest = current_build(directory, fp)
            if manifest is not None:
                break
        if manifest is None:
            directory = default_build_dir(fp)
            manifest = _build(directory, fp)
        module = None
        if manifest is not None and not manifest.get("failed"):
            spec = importlib.util.spec_from_file_location(
                MODULE, extension_path(directory), loader=importlib.machinery.ExtensionFileLoader(
                    MODULE, str(extension_path(directory))))
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
        _state.update(exports=(manifest or {}).get("exports", {}) if module else {}, module=module)
        for record in KERNELS.values():
            _bind(record)


@contextlib.contextmanager
def build_lock(directory: Path, say) -> Iterator[None]:
    """Hold the build directory's lock (one build at a time, for the processes that start
    together); `say` gets a line if another process holds it."""
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / (MODULE + ".lock"), "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            say(f"avic: waiting for another process compiling the kernels into {directory}")
            fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _build(directory: Path, fp: str) -> dict:
    """Run avic_control.aot into `directory` (its lines on stderr), saying so before and how long
    it took after; its manifest, or the one recording a failure (then this and later processes
    use numba's JIT, without retrying)."""
    sys.stderr.write("avic: compiling the kernels (the first run after an install or an edit of a kernel; "
                     "about a minute)\n")
    sys.stderr.flush()
    start = time.monotonic()
    code = subprocess.run([sys.executable, "-m", "avic_control.aot", "--out", str(directory)],
                          stdout=subprocess.DEVNULL, cwd=PACKAGE.parent).returncode   # -m: the cwd's package
    manifest = current_build(directory, fp) or {"fingerprint": fp, "failed": f"exit code {code}"}
    if manifest.get("failed"):
        sys.stderr.write(f"avic: numba's JIT compiles each kernel at its first call instead "
                         f"(python -m avic_control.aot to retry the build)\n")
    else:
        sys.stderr.write(f"avic: kernels ready in {time.monotonic() - start:.0f} s\n")
    return manifest


# --- the fronts' argument checks ----------------------------------------------------------------
def check_expression(spec, value: str, env: dict) -> str:
    """A Python expression true when `value` has the numba type `spec` describes (avic_control.aot's
    type_spec: numba.typeof's answer for it); names it needs go into env."""
    import numpy as np
    kind = spec[0]
    if kind == "scalar":
        scalars = {"float64": (float, np.float64), "int64": (int, np.int64), "bool": (bool, np.bool_)}
        env[f"_s_{spec[1]}"] = frozenset(scalars[spec[1]])
        return f"type({value}) in _s_{spec[1]}"
    if kind == "none":
        return f"{value} is None"
    if kind == "array":
        _, dtype, ndim, layout, mutable, aligned = spec
        env["_ndarray"], env[f"_d_{dtype}"] = np.ndarray, np.dtype(dtype)
        flags = {"C": ["_f.c_contiguous"], "F": ["_f.f_contiguous"], "A": []}[layout]
        flags += ["_f.writeable" if mutable else "not _f.writeable"] + (["_f.aligned"] if aligned else [])
        return (f"(type({value}) is _ndarray and {value}.dtype is _d_{dtype} and {value}.ndim == {ndim} "
                f"and (_f := {value}.flags) is not None and " + " and ".join(flags) + ")")
    if kind == "tuple":
        items = spec[1]
        parts = [f"type({value}) is tuple", f"len({value}) == {len(items)}"]
        parts += [check_expression(item, f"{value}[{i}]", env) for i, item in enumerate(items)]
        return "(" + " and ".join(parts) + ")"
    raise ValueError(f"unknown type spec {spec!r}")


def _immutable(spec) -> bool:
    """A tuple of scalars (or of such tuples): its identity fixes its type."""
    return spec[0] in ("scalar", "none") or (spec[0] == "tuple" and all(map(_immutable, spec[1])))


def _keep(cell: list, value) -> bool:
    cell[0] = value
    return True


def _bind(record: Kernel) -> None:
    """Set the front's implementation: the compiled exports in order, then numba's JIT. A tuple
    of scalars that passed its check is remembered (a strong reference, so its id is not
    reused): the pieces pass the same constants' tuple every call, checked once."""
    exports = _state["exports"].get(record.name, [])
    env = {"_jit": _jit_call(record), "_keep": _keep}
    lines = [f"def dispatch({record.params}):"]
    params = record.params.split(", ") if record.params else []
    for i, (export, specs, signature) in enumerate(exports):
        env[f"_aot{i}"] = getattr(_state["module"], export)
        checks = []
        for j, (spec, param) in enumerate(zip(specs, params)):
            check = check_expression(spec, param, env)
            if spec[0] == "tuple" and _immutable(spec):
                env[f"_c{i}_{j}"] = [None]
                check = f"({param} is _c{i}_{j}[0] or ({check} and _keep(_c{i}_{j}, {param})))"
            checks.append(check)
        lines += [f"    if {' and '.join(checks) or 'True'}:", f"        return _aot{i}({record.params})"]
        record.front.signatures.append(signature)
    lines.append(f"    return _jit({record.params})")
    exec("\n".join(lines) + "\n", env)
    record.namespace["_impl"] = env["dispatch"]
