"""The ahead-of-time build of the compiled kernels (:mod:`startrack.compiled`): ``python -m startrack.app.kernels``.

:func:`build` compiles every kernel for the argument types a workload and the recorded
``signatures.json`` met into one extension module (``numba.pycc``), releasing the GIL in the wrappers
of the ``nogil`` kernels as numba's dispatchers do (:func:`_releasing_the_gil`), and notes the kernels
whose source uses BLAS/LAPACK (:func:`_calls_linalg`), whose modules a process loads before their first
call. Only a build imports this module (and numba); a process that runs the built kernels needs
:mod:`startrack.compiled` alone.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path

from startrack.compiled import (
    _KERNELS,
    _MODULE,
    Kernel,
    _kernel_modules,
    _signatures,
    _stamp,
    _stamped_modules,
    _switch_to_numba,
    kernels_dir,
)

_LINALG_NAMES = frozenset({"linalg", "dot", "vdot"})


def _calls_linalg(kernel: Kernel, seen: set | None = None) -> bool:
    """Whether ``kernel``'s source, or that of a kernel it calls by name, uses BLAS/LAPACK: ``np.linalg``,
    ``np.dot``/``vdot``/``.dot`` or the ``@`` operator (read from the source: a build's compiled code
    keeps no inspectable IR). A kernel missed here only takes the usual import of ``scipy.linalg``."""
    import ast
    import inspect
    import textwrap

    seen = set() if seen is None else seen
    if id(kernel) in seen:
        return False
    seen.add(id(kernel))
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(kernel.py_func)))
    except (OSError, TypeError, SyntaxError):
        return True  # no source to read: assume it does (the modules are then loaded before its first call)
    by_func = {k.py_func: k for k in _KERNELS}
    names = kernel.py_func.__globals__
    for node in ast.walk(tree):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.MatMult):
            return True
        if isinstance(node, ast.Attribute) and node.attr in _LINALG_NAMES:
            return True
        if isinstance(node, ast.Name) and node.id != kernel.__name__:
            value = names.get(node.id)  # a Kernel, or its dispatcher once numba took over
            callee = value if isinstance(value, Kernel) else by_func.get(getattr(value, "py_func", None))
            if callee is not None and _calls_linalg(callee, seen):
                return True
    return False


def _numba_type(key: str):
    """The numba type a key of :func:`_type_key` names."""
    from numba.core import types

    if "[" not in key:
        return types.boolean if key == "bool" else getattr(types, key)
    name, rest = key[:-1].split("[")
    dtype = types.boolean if name == "bool" else getattr(types, name)
    ndim = int("".join(c for c in rest if c.isdigit()))
    layout = next(c for c in rest if c in "CFA")
    return types.Array(dtype, ndim, layout, readonly="r" in rest, aligned="u" not in rest)


@contextlib.contextmanager
def _releasing_the_gil():
    """numba's ahead-of-time compiler (``numba.pycc``) wraps every export in a wrapper that holds the GIL:
    within this block, the wrappers of the kernels declared ``nogil=True`` release it around the compiled
    call, as their numba dispatchers do. Without it, a kernel running in one thread stops every other
    Python thread of the process (the database builds overlap their sorts with writing the cache file:
    docs/architecture.md)."""
    import numba.pycc.compiler as pycc_compiler

    nogil = {k.py_func for k in _KERNELS if k.options.get("nogil")}
    plain = getattr(pycc_compiler, "compile_extra", None)
    if plain is None:  # a numba whose compiler is laid out otherwise: built as it is (holding the GIL)
        yield
        return

    def compile_extra(typingctx, targetctx, func, args, return_type, flags, *rest, **kwargs):
        if func in nogil:
            flags = flags.copy()
            flags.release_gil = True
        return plain(typingctx, targetctx, func, args, return_type, flags, *rest, **kwargs)

    pycc_compiler.compile_extra = compile_extra
    try:
        yield
    finally:
        pycc_compiler.compile_extra = plain


def build(workload=None, verbose: bool = True) -> Path:
    """Compile every kernel ahead of time for the argument types met (needs numba and a C compiler).

    The types are those the kernels meet while ``workload()`` runs (when given; the application's
    is :func:`startrack.app.kernels.workload`) and those of ``signatures.json``. Writes
    ``startrack_kernels_<stamp>.so`` and ``build.json`` (the stamp and the exports) into
    :func:`kernels_dir` and returns the module's path.
    """
    import tempfile

    from numba.pycc import CC

    _kernel_modules()
    _switch_to_numba()
    if workload is not None:
        workload()
    d = kernels_dir()
    d.mkdir(parents=True, exist_ok=True)
    known = json.loads((d / "signatures.json").read_text()) if (d / "signatures.json").exists() else {}
    seen = _signatures()
    cc = CC(_MODULE)
    cc.target_cpu = "host"  # numba's own compilations target the host too
    cc.verbose = False
    exports: dict[str, dict[str, str]] = {}
    linalg: list[str] = []
    stale = 0
    for k in _KERNELS:
        met = set(seen.get(k.export_name, []))
        keys = sorted(met | set(known.get(k.export_name, [])))
        uses_linalg = bool(keys) and _calls_linalg(k)
        for i, key in enumerate(keys):
            try:
                args = tuple(_numba_type(x) for x in key.split(","))
                k._dispatcher.compile(args)
                sig = next(o.signature for o in k._dispatcher.overloads.values() if tuple(o.signature.args) == args)
            except Exception as exc:  # noqa: BLE001 - a type numba cannot compile: calls of it compile
                if key not in met:  # recorded by an older version of the kernel: forget it
                    stale += 1
                    known[k.export_name].remove(key)
                elif verbose:
                    print(f"skipped {k.export_name}({key}): {type(exc).__name__}", file=sys.stderr)
                continue
            export = f"{k.export_name}__{i}"
            cc.export(export, sig)(k.py_func)
            exports.setdefault(k.export_name, {})[key] = export
            if uses_linalg:
                linalg.append(export)
    if stale:
        (d / "signatures.json").write_text(json.dumps(known, indent=1, sort_keys=True))
        if verbose:
            print(f"startrack: {stale} recorded argument type(s) the current kernels no longer take were dropped")
    modules = _stamped_modules()
    stamp = _stamp(modules)
    with tempfile.TemporaryDirectory(prefix="startrack_kernels_") as tmp, _releasing_the_gil():
        cc.output_dir = tmp
        cc.output_file = f"{_MODULE}_{stamp}.so"
        cc.compile()
        target = d / cc.output_file
        os.replace(Path(tmp) / cc.output_file, target)
    for old in d.glob(f"{_MODULE}_*.so"):
        if old != target:
            old.unlink(missing_ok=True)
    meta = {"stamp": stamp, "modules": modules, "file": target.name, "exports": exports, "linalg": linalg}
    (d / "build.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
    if verbose:
        n = sum(len(v) for v in exports.values())
        print(f"startrack: {n} kernel signatures of {len(exports)} kernels compiled into {target}")
    return target


__all__ = ["build"]
