"""`python -m avic_control.aot [--out DIR]`: compile every kernel ahead of time (avic_control.jit).

Three steps, a line each on stderr and one at most every 5 s meanwhile (--verbose: one per
signature compiled; --quiet: failures only):
1. record: the pieces run a few steps as plain Python, every scenario, both controllers, both IK
   methods, through ClosedLoop.step and ClosedLoop.fill as the nodes and `avic sim` call them,
   and the analyses' kinematics; each kernel records numba.typeof of the arguments of its
   outermost calls.
2. compile: numba compiles each kernel for each recorded signature with jit.py's options
   (njit(error_model="numpy"), no fastmath), behind a one-line export that calls it.
3. link: numba.pycc builds the extension module; it and its manifest (the fingerprint, and per
   kernel its exports with their argument types) replace the previous build atomically.
DIR defaults to jit.default_build_dir (the package directory, or the user cache's where that is
read-only). One build at a time per directory (jit.build_lock); a build already current is left
as it is (--force: rebuilt). Exit 0 on success; 1 with the cause on stderr if numba or the C
compiler fail, recorded in the manifest (processes then use numba's JIT without retrying).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from avic_control import jit


def type_spec(t):
    """The JSON form of a numba type that jit.check_expression checks, None for any other type."""
    from numba.core import types
    if isinstance(t, types.Boolean):
        return ["scalar", "bool"]
    if isinstance(t, (types.Integer, types.Float)) and str(t) in ("int64", "float64"):
        return ["scalar", str(t)]
    if isinstance(t, types.NoneType):
        return ["none"]
    if isinstance(t, types.Array) and isinstance(t.dtype, (types.Integer, types.Float, types.Boolean)):
        dtype = "bool" if isinstance(t.dtype, types.Boolean) else str(t.dtype)
        return ["array", dtype, t.ndim, t.layout, bool(t.mutable), bool(t.aligned)]
    if isinstance(t, types.BaseTuple):
        items = [type_spec(item) for item in t.types]
        return None if any(item is None for item in items) else ["tuple", items]
    return None


def record_workload() -> None:
    """Run what calls the kernels, as plain Python (jit.start_build), for their argument types."""
    # Imported here, after jit.start_build(): their kernels must be decorated in build mode.
    from avic_control.build import IK_METHODS
    from avic_control.loop import ClosedLoop
    from avic_control.scenario import build_arm, list_scenarios, load_scenario

    for name, _ in list_scenarios():
        scenario = load_scenario(name)
        arm = build_arm(scenario)
        for controller in ("avic", "classical"):
            for ik in IK_METHODS:
                loop = ClosedLoop(scenario, controller, ik)
                cols = loop.run(12)
                arm.tool_kinematics(cols["q"])
                loop.plant.environment.schedule.over(cols["t"])
        q = loop.plant.q.copy()
        arm.fk(q), arm.manipulability(q), arm.manipulability_gradient(q), arm.jacobian(q)


def compile_kernels(out: Path, fp: str, say) -> None:
    import numpy as np
    from numba.pycc import CC

    start = time.monotonic()
    say("aot: recording the kernels' argument types (a few steps of every scenario, as plain Python)")
    with np.errstate(all="ignore"):   # plain Python warns where the kernels' error model is numpy's
        record_workload()
    todo = [(record, sig) for record in jit.KERNELS.values() for sig in sorted(record.seen, key=str)]
    say(f"aot: compiling {len(todo)} signatures of {len(jit.KERNELS)} kernels "
        f"({time.monotonic() - start:.0f} s so far)")
    with tempfile.TemporaryDirectory(dir=out, prefix=".aot-") as tmp:
        cc = CC(jit.MODULE)
        cc.output_dir = tmp
        cc.verbose = False
        exports: dict[str, list] = {}
        for i, (record, sig) in enumerate(todo):
            specs = [type_spec(t) for t in sig]
            if any(s is None for s in specs):
                say(f"aot: {record.name}{sig}: a type the fronts do not check; left to the JIT", always=True)
                continue
            dispatcher = jit.jit_dispatcher(record, cache=False)
            dispatcher.compile(sig)
            signature = dispatcher.overloads[tuple(sig)].signature
            env = {"_kernel": dispatcher}
            params = ", ".join(f"a{j}" for j in range(len(sig)))
            exec(f"def export({params}):\n    return _kernel({params})\n", env)
            name = f"k{i}"
            cc.export(name, signature)(env["export"])
            exports.setdefault(record.name, []).append([name, specs, str(signature)])
            say(f"aot: {i + 1}/{len(todo)} {record.name} ({time.monotonic() - start:.0f} s)", progress=True)
        say(f"aot: linking {jit.MODULE} with the C compiler ({time.monotonic() - start:.0f} s so far)")
        cc.compile()
        built = Path(tmp) / Path(cc.output_file).name
        os.replace(built, jit.extension_path(out))
        manifest = Path(tmp) / "manifest.json"
        manifest.write_text(json.dumps({"fingerprint": fp, "exports": exports}, indent=1))
        os.replace(manifest, jit.manifest_path(out))
    say(f"aot: kernels compiled into {jit.extension_path(out)} in {time.monotonic() - start:.0f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m avic_control.aot", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="the build's directory (default: the package directory, "
                                                 "or ~/.cache/avic/kernels/<fingerprint> where it is read-only)")
    parser.add_argument("--force", action="store_true", help="compile even if the build there is current")
    parser.add_argument("--quiet", action="store_true", help="print only failures")
    parser.add_argument("--verbose", action="store_true", help="one line per signature compiled")
    args = parser.parse_args(argv)
    jit.start_build()
    fp = jit.fingerprint()
    out = args.out or jit.default_build_dir(fp)

    last = [time.monotonic()]

    def say(line: str, verbose: bool = False, always: bool = False, progress: bool = False) -> None:
        """A line on stderr: always; else unless --quiet, a verbose one with --verbose only, a
        progress one with --verbose or 5 s after the last line."""
        due = args.verbose or not (verbose or progress) or (progress and time.monotonic() - last[0] >= 5)
        if always or (due and not args.quiet):
            print(line, file=sys.stderr, flush=True)
            last[0] = time.monotonic()

    def current() -> bool:
        return not (jit.current_build(out, fp) or {"failed": True}).get("failed")

    if not args.force and current():
        say(f"aot: the kernels in {out} are compiled and current", verbose=True)
        return 0
    try:
        with jit.build_lock(out, lambda line: say(line, always=True)):
            if not args.force and current():   # built by the process that held the lock
                return 0
            compile_kernels(out, fp, say)
    except Exception as exc:   # numba, the C compiler, the file system: one line, exit 1
        reason = f"{type(exc).__name__}: {(str(exc).strip().splitlines() or [''])[0]}"
        print(f"aot: compiling the kernels failed: {reason}", file=sys.stderr)
        with contextlib.suppress(OSError):   # the processes that find this use the JIT, without retrying
            jit.manifest_path(out).write_text(json.dumps({"fingerprint": fp, "failed": reason}))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
