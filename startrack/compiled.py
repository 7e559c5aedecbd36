"""Compiled kernels: numba functions, used ahead-of-time compiled when built, else compiled on first use.

Importing numba and initialising its compiler costs ~0.5 s and ~110 MB in every process, about what
a whole identification of a frame needs besides (issue 13). The stages' kernels are therefore
declared with :func:`njit` (in place of ``numba.njit``), which returns a :class:`Kernel`:

- when an ahead-of-time build of the kernels exists (``python -m startrack.app.kernels``, which writes
  one extension module under :func:`kernels_dir`; see :func:`startrack.compiled_build.build`) and was built from the
  same kernel sources, numba, numpy, Python and CPU, a call whose argument types the build holds runs
  the built code, and numba is never imported;
- otherwise (no build, another argument type, ``STARTRACK_JIT=1``), numba is imported, every kernel
  becomes a ``numba.njit`` dispatcher with its options (``cache=True``: compiled once per machine,
  then loaded), and the call runs it.

Both run the same numba compilation of the same Python source (no fastmath), so results are the same.
The build compiles the signatures the kernels are called with on a short workload (frames of the
paper's camera, nominal and drifted, through centroiding and identification:
:func:`startrack.app.kernels.workload`) and those in
``<cache folder>/kernels/signatures.json``, where every process that had to compile appends the
types it met.

Kernels call other kernels by their module-level names; numba resolves those when it compiles, so
switching to numba replaces every :class:`Kernel` in the modules' globals by its dispatcher.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import platform
import sys
import threading
from pathlib import Path

import numpy as np

#: every kernel declared so far, in declaration order
_KERNELS: list[Kernel] = []
#: the ahead-of-time module: None before it was looked for, False when there is none (or a stale one)
_AOT = None
#: held while the build is looked for and loaded: a process whose first kernel calls come from several threads
#: at once (a database build's parts) saw the build half loaded, as no build, and switched to numba
_AOT_LOCK = threading.RLock()
#: the loaded build: its module, the exports of each kernel and those that call BLAS/LAPACK
_BUILT: dict = {}
_JIT_ON = False
_ENV_JIT = "STARTRACK_JIT"
_MODULE = "startrack_kernels"


class Kernel:
    """A numba function run ahead-of-time compiled when possible (see the module docstring).

    Attributes
    ----------
    py_func : callable
        The Python function.
    options : dict
        Its ``numba.njit`` options.
    """

    def __init__(self, py_func, options: dict):
        self.py_func = py_func
        self.options = dict(options)
        self.__name__ = py_func.__name__
        self.__qualname__ = py_func.__qualname__
        self.__module__ = py_func.__module__
        self.__doc__ = py_func.__doc__
        self.__wrapped__ = py_func
        self._dispatcher = None
        self._aot: dict = {}
        _KERNELS.append(self)
        if _AOT:
            _take_built(self)

    @property
    def export_name(self) -> str:
        return f"{self.__module__}.{self.__name__}".replace(".", "__")

    @property
    def dispatcher(self):
        """The ``numba.njit`` dispatcher (numba imported and every kernel switched over on first use)."""
        if self._dispatcher is None:
            _switch_to_numba()
        return self._dispatcher

    def __call__(self, *args, **kwargs):
        if not _JIT_ON and not kwargs:
            aot = self._aot
            if aot:  # an array's key made inline (most arguments are arrays: _arg_key costs a call each)
                fn = aot.get(
                    tuple(
                        [
                            (a.dtype, a.ndim, _LAYOUT_BITS[a.flags.num & _FLAG_BITS]) if type(a) is _ND else _arg_key(a)
                            for a in args
                        ]
                    )
                )
            else:
                fn = _aot_function(self, args)
            if fn is not None:
                return fn(*args)
        return self.dispatcher(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<startrack kernel {self.__module__}.{self.__name__}>"


def njit(fn=None, **options):
    """``numba.njit`` without importing numba: ``@njit(cache=True, nogil=True)`` returns a :class:`Kernel`."""
    if fn is None:
        return lambda f: Kernel(f, options)
    return Kernel(fn, options)


# ---- argument types ---------------------------------------------------------------------------------
_ND = np.ndarray
#: numpy's flag bits an array's numba type depends on: C_CONTIGUOUS, F_CONTIGUOUS, ALIGNED, WRITEABLE
_C, _F, _ALIGNED, _WRITEABLE = 0x1, 0x2, 0x100, 0x400
_FLAG_BITS = _C | _F | _ALIGNED | _WRITEABLE
#: those bits as numba reads them, by index: C-contiguous is layout C also when F-contiguous too (a 1-D
#: array, a dimension of one), so the F bit is dropped then
_LAYOUT_BITS = tuple(b & ~_F if b & _C else b for b in range(_FLAG_BITS + 1))


def _arg_key(a):
    """``a``'s numba type as a hashable key (arrays: dtype, ndim and :data:`_LAYOUT_BITS`: layout, mutability
    and alignment); None for an argument no build holds (numba compiles the call). See :func:`_key_of_text`.

    :meth:`Kernel.__call__` makes an array's key inline: the same tuple for the dtypes a build holds (for
    another it makes a key no build holds, where this gives None: numba compiles the call either way)."""
    t = type(a)
    if t is float:
        return _F8
    if t is int:
        return _I8
    if t is bool:
        return _B1
    if t is _ND:
        if a.dtype.kind not in "biuf":
            return None
        return (a.dtype, a.ndim, _LAYOUT_BITS[a.flags.num & _FLAG_BITS])
    if isinstance(a, (np.integer, np.floating, np.bool_)):
        return ("scalar", a.dtype)
    return None


_F8, _I8, _B1 = (("scalar", np.dtype(x)) for x in ("float64", "int64", "bool"))


def _key_of_text(text: str):
    """The :func:`_arg_key` of one argument type named as in ``build.json`` (``float32[2C]``, ``int64``...)."""
    if "[" not in text:
        return ("scalar", np.dtype(text))
    name, rest = text[:-1].split("[")
    ndim = int("".join(c for c in rest if c.isdigit()))
    layout = next(c for c in rest if c in "CFA")
    bits = {"C": _C, "F": _F, "A": 0}[layout] | ("r" not in rest) * _WRITEABLE | ("u" not in rest) * _ALIGNED
    return (np.dtype(name), ndim, bits)


def _dtype_name(dt) -> str:
    return "bool" if dt.kind == "b" else dt.name


def _type_key(numba_type) -> str | None:
    """:func:`_arg_key` of a numba type (build side)."""
    from numba.core import types
    from numba.np.numpy_support import as_dtype

    if isinstance(numba_type, types.Literal):
        return None  # a constant argument of a kernel-to-kernel call: never a call from Python
    if isinstance(numba_type, types.Array):
        name = _dtype_name(as_dtype(numba_type.dtype))
        return (
            f"{name}[{numba_type.ndim}{numba_type.layout}{'' if numba_type.mutable else 'r'}"
            f"{'' if numba_type.aligned else 'u'}]"
        )
    if isinstance(numba_type, types.Boolean):
        return "bool"
    if isinstance(numba_type, (types.Integer, types.Float)):
        return str(numba_type)
    return None


# ---- the ahead-of-time module ----------------------------------------------------------------------
def kernels_dir() -> Path:
    """``$STARTRACK_KERNELS_DIR``, else ``<cache folder>/kernels`` (see :func:`startrack.io_util.cache_dir`)."""
    env = os.environ.get("STARTRACK_KERNELS_DIR")
    if env:
        return Path(env).expanduser()
    from startrack.io_util import cache_dir

    return cache_dir() / "kernels"


#: the module whose ``workload()`` a build runs to learn its argument types (part of the stamp: a build made
#: before the workload grew lacks the types it added, and set-up's ``--if-stale`` then builds again)
WORKLOAD_MODULE = "startrack.app.kernels"
BUILD_MODULE = "startrack.compiled_build"
"""The module that compiles the build (:mod:`startrack.compiled_build`): its source is stamped too."""


def _stamp(modules=None) -> str:
    """What a build depends on: the kernel sources, the workload's, numba, numpy, Python, the CPU.

    ``modules``: the kernel modules whose sources count (a build records those it compiled, and a
    process checks the same ones); default :data:`KERNEL_MODULES` and the modules of every kernel
    declared so far.
    """
    h = hashlib.sha256()
    # by module name, not path: a moved checkout or a git worktree of the same sources reuses the build;
    # the sources are found without importing the modules (a process that only centroids imports
    # neither the identification nor the calibration kernels)
    names = _stamped_modules() if modules is None else set(modules)
    files = {name: _module_file(name) for name in names}
    files[__name__] = __file__
    files[WORKLOAD_MODULE] = _module_file(WORKLOAD_MODULE)  # the types a build holds are its workload's
    files[BUILD_MODULE] = _module_file(BUILD_MODULE)  # how it compiles them (e.g. releasing the GIL)
    for name in sorted(files):
        h.update(name.encode())
        h.update(Path(files[name]).read_bytes() if files[name] else b"<missing>")
    h.update(f"numba {_numba_version()} numpy {np.__version__} {sys.version} {platform.machine()} {_cpu()}".encode())
    return h.hexdigest()[:16]


def _stamped_modules() -> list[str]:
    """:data:`KERNEL_MODULES` and the modules of every kernel declared so far, sorted."""
    return sorted(set(KERNEL_MODULES) | {k.__module__ for k in _KERNELS if k.__module__ in sys.modules})


def _module_file(name: str) -> str | None:
    """The source file of module ``name``: its ``__file__`` once imported, else found in its package's
    folders without importing the module (its package is imported; None when not found)."""
    mod = sys.modules.get(name)
    if mod is not None and getattr(mod, "__file__", None):
        return mod.__file__
    parent, _, leaf = name.rpartition(".")
    try:
        spec = importlib.util.find_spec(parent)  # imports the parent's parents, not the parent
    except (ImportError, ValueError):
        return None
    for folder in (spec.submodule_search_locations or []) if spec is not None else []:
        path = Path(folder) / f"{leaf}.py"
        if path.is_file():
            return str(path)
    return None


def _numba_version() -> str:
    """numba's version file, read without importing numba (importlib.metadata costs ~15 ms)."""
    spec = importlib.util.find_spec("numba")
    if spec is None or not spec.origin:
        return "absent"
    try:
        return (Path(spec.origin).parent / "_version.py").read_text()
    except OSError:
        return "unknown"


def _cpu() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor()
    lines = [x for x in text.splitlines() if x.startswith(("model name", "flags"))]
    return "\n".join(sorted(set(lines)))


def _kernel_modules() -> None:
    """Import every module that declares kernels (so that the stamp covers them all)."""
    import importlib

    for name in KERNEL_MODULES:
        importlib.import_module(name)


#: the modules that declare kernels
KERNEL_MODULES = (
    "startrack.calibrate.frame_fit_kernels",
    "startrack.camera_kernels",
    "startrack.catalog_kernels",
    "startrack.catalog_parse",
    "startrack.centroid.background",
    "startrack.centroid.detect",
    "startrack.centroid.gain",
    "startrack.centroid.measure",
    "startrack.centroid.row_stats",
    "startrack.centroid.saturated",
    "startrack.centroid.smooth",
    "startrack.centroid.sparse",
    "startrack.identify.acceptance_kernels",
    "startrack.identify.audit_kernels",
    "startrack.identify.audit_pass_kernels",
    "startrack.identify.batch_kernels",
    "startrack.identify.binomial",
    "startrack.identify.chord_pairs",
    "startrack.identify.extend_kernels",
    "startrack.identify.kvector",
    "startrack.identify.ndkv_build",
    "startrack.identify.ndkv_kernels",
    "startrack.identify.ndsia_kernels",
    "startrack.identify.pyramid_kernels",
    "startrack.identify.stable_sort",
    "startrack.identify.robust_kernels",
    "startrack.identify.sigma_start",
    "startrack.identify.sky_grid_kernels",
    "startrack.identify.star_lists",
    "startrack.identify.triangle_kernels",
    "startrack.identify.verify_kernels",
    "startrack.render.sensor_kernels",
)


def _load_aot():
    """Look for the build and load it, once (under :data:`_AOT_LOCK`: another thread waits for the result)."""
    global _AOT
    with _AOT_LOCK:
        if _AOT is None:
            mod = _loaded_build()
            if mod is not None:  # every kernel declared so far takes its functions before the build is seen
                for k in list(_KERNELS):
                    _take_built(k)
            _AOT = False if mod is None else mod


def _loaded_build():
    """The build's module (its exports in :data:`_BUILT`), or None (no build, a stale one, or ``STARTRACK_JIT``
    set)."""
    if os.environ.get(_ENV_JIT, "") not in ("", "0"):
        return None
    try:
        d = kernels_dir()
        meta = json.loads((d / "build.json").read_text())
        if meta.get("stamp") != _stamp(meta.get("modules")):
            return None
        path = d / meta["file"]
        loader = importlib.machinery.ExtensionFileLoader(_MODULE, str(path))
        spec = importlib.util.spec_from_file_location(_MODULE, path, loader=loader)
        mod = importlib.util.module_from_spec(spec)
        loader.exec_module(mod)
    except Exception:  # noqa: BLE001 - no usable build: numba compiles on first use
        return None
    _BUILT.update(module=mod, exports=meta.get("exports", {}), linalg=set(meta.get("linalg", [])))
    return mod


def _take_built(k: Kernel) -> None:
    """Give ``k`` the built functions of its argument types (a kernel of a module imported after the
    build was loaded takes them when it is declared)."""
    mod, linalg = _BUILT["module"], _BUILT["linalg"]
    for text, export in _BUILT["exports"].get(k.export_name, {}).items():
        fn = getattr(mod, export, None)
        if fn is not None:
            key = tuple(_key_of_text(x) for x in text.split(","))
            k._aot[key] = _linalg_first(k, key, fn) if export in linalg else fn


def _linalg_first(kernel: Kernel, key: tuple, fn):
    """``fn`` (a built kernel that calls BLAS/LAPACK) preceded, on its first call, by
    :func:`_load_cython_linalg`; the call then puts ``fn`` itself in its place."""

    def first(*args):
        _load_cython_linalg()
        kernel._aot[key] = fn
        return fn(*args)

    return first


#: scipy's Cython BLAS and LAPACK modules, from which numba's compiled code takes its linear algebra
CYTHON_LINALG = ("scipy.linalg.cython_blas", "scipy.linalg.cython_lapack")


def _load_cython_linalg() -> None:
    """Load :data:`CYTHON_LINALG` as modules of their own, without the ``scipy.linalg`` package.

    A kernel that calls BLAS or LAPACK (``np.linalg``, a matrix product) imports
    ``scipy.linalg.cython_blas``/``cython_lapack`` by name on its first such call (numba takes the
    functions from them), and importing them the usual way first imports all of ``scipy.linalg``
    (~40 ms and 6 MB of start-up that no kernel uses). Loaded here (the same extension modules,
    registered under the same names in ``sys.modules``), the kernels' import finds them. It is run
    before the first call of a built kernel that the build found calling them (``build.json``'s
    ``linalg``; a process that only centroids loads no scipy). A later ``import scipy.linalg`` works
    as usual; only the attributes ``scipy.linalg.cython_blas``/``cython_lapack`` are then absent
    (``from scipy.linalg import cython_lapack`` still works). Nothing is done when ``scipy.linalg`` is
    already imported or scipy is absent; a module that fails to load is left to the usual import.
    """
    if "scipy.linalg" in sys.modules:
        return
    try:
        spec = importlib.util.find_spec("scipy")
    except (ImportError, ValueError):
        return
    if spec is None or not spec.submodule_search_locations:
        return
    folder = Path(next(iter(spec.submodule_search_locations))) / "linalg"
    for name in CYTHON_LINALG:
        if name in sys.modules:
            continue
        short = name.rsplit(".", 1)[1]
        path = next(
            (folder / (short + s) for s in importlib.machinery.EXTENSION_SUFFIXES if (folder / (short + s)).is_file()),
            None,
        )
        if path is None:
            return
        try:
            loader = importlib.machinery.ExtensionFileLoader(name, str(path))
            mod = importlib.util.module_from_spec(importlib.util.spec_from_file_location(name, path, loader=loader))
            sys.modules[name] = mod
            loader.exec_module(mod)
        except Exception:  # noqa: BLE001 - the usual import (of the whole package) is left to do it
            sys.modules.pop(name, None)
            return


def build_is_current() -> bool:
    """Whether an ahead-of-time build of the current kernel sources exists and loads here."""
    if _AOT is None:
        _load_aot()
    return bool(_AOT)


def _aot_function(kernel: Kernel, args):
    if _AOT is None:
        _load_aot()
    if not kernel._aot:
        if not _AOT:
            return None
        _take_built(kernel)  # declared by another thread while the build loaded (or nothing of it is built)
        if not kernel._aot:
            return None
    return kernel._aot.get(tuple(map(_arg_key, args)))


# ---- numba ------------------------------------------------------------------------------------------
def _switch_to_numba() -> None:
    """Import numba, make every kernel's dispatcher and put the dispatchers in the modules' globals."""
    global _JIT_ON
    import numba

    from startrack.work_clock import count_compilation

    count_compilation()  # time budgets leave out what numba compiles from here on
    for k in _KERNELS:
        if k._dispatcher is None:
            k._dispatcher = numba.njit(**k.options)(k.py_func)
    by_id = {id(k): k for k in _KERNELS}
    for name, mod in list(sys.modules.items()):
        if not name.startswith("startrack") or mod is None:
            continue
        g = vars(mod)
        for attr, value in list(g.items()):
            if id(value) in by_id and value is by_id[id(value)]:
                g[attr] = value._dispatcher
    if not _JIT_ON:
        _JIT_ON = True
        import atexit

        atexit.register(record_signatures)


def _signatures() -> dict[str, list[str]]:
    """Argument-type keys of every compiled overload, per kernel export name."""
    out = {}
    for k in _KERNELS:
        if k._dispatcher is None:
            continue
        keys = []
        for sig in k._dispatcher.signatures:
            parts = [_type_key(t) for t in sig]
            if all(p is not None for p in parts):
                keys.append(",".join(parts))
        if keys:
            out[k.export_name] = keys
    return out


def record_signatures() -> None:
    """Append the argument types this process compiled to ``signatures.json`` (for the next build);
    nothing when it compiled none. Runs at exit (``atexit``; a forked worker registers it with
    multiprocessing, whose children end without ``atexit``)."""
    if not _JIT_ON:
        return
    try:
        d = kernels_dir()
        d.mkdir(parents=True, exist_ok=True)
        path = d / "signatures.json"
        known = json.loads(path.read_text()) if path.exists() else {}
        new = _signatures()
        merged = {n: sorted(set(known.get(n, [])) | set(new.get(n, []))) for n in set(known) | set(new)}
        if merged != known:
            from startrack.io_util import atomic_path

            with atomic_path(path, suffix=".json") as tmp:
                Path(tmp).write_text(json.dumps(merged, indent=1, sort_keys=True))
    except Exception:  # noqa: BLE001 - a cache that cannot be written: the next build knows less
        pass


# ---- the build ----------------------------------------------------------------------------------------
#: attributes whose use in a kernel's source means BLAS/LAPACK (``np.linalg.*``, ``np.dot``, ``a.dot(b)``)
__all__ = ["Kernel", "njit", "kernels_dir", "record_signatures", "KERNEL_MODULES", "BUILD_MODULE"]
