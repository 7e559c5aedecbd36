"""startrack.compiled: argument types named as numba names them, and an ahead-of-time build that runs
without numba and returns what numba's own compilation returns (a stale build is never used)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from startrack.compiled import _KERNELS, Kernel, _arg_key, _key_of_text, _type_key


def _arrays():
    a = np.arange(12.0).reshape(3, 4)
    ro = np.arange(5, dtype=np.int32)
    ro.flags.writeable = False
    return [
        a,
        a.T,  # F layout
        a[:, ::2],  # A layout
        a.astype(np.float32),
        np.zeros(3, np.bool_),
        np.zeros((2, 2, 2), np.uint16),
        ro,
        np.zeros(0, np.int64),
        np.zeros((1, 4)),  # C- and F-contiguous: numba's C
        np.zeros((0, 2)),  # an empty frame's centroids: both too
        np.zeros((4, 1), np.int64)[::2],  # a strided column: still both
        np.asfortranarray(np.zeros((3, 2))),
    ]


@pytest.mark.parametrize("value", [*_arrays(), 1.5, 3, True, np.float32(2.0), np.int64(7), np.bool_(False)])
def test_argument_keys_agree_with_numba_typeof(value):
    import numba

    text = _type_key(numba.typeof(value))
    assert text is not None
    assert _arg_key(value) == _key_of_text(text)


def test_unsupported_arguments_have_no_key():
    assert _arg_key(None) is None
    assert _arg_key((1, 2)) is None
    assert _arg_key(np.zeros(3, dtype=[("a", "f8")])) is None


_CALL = """
import json, sys
import numpy as np
from startrack.identify.kvector import kvector_bounds_many, build_kvector
kv = build_kvector(np.random.default_rng(3).random(500))
lo = np.linspace(0, 1, 40); hi = lo + 0.05
s = np.empty(40, np.int64); e = np.empty(40, np.int64)
kvector_bounds_many(kv.sorted_values, kv.K, kv.m, kv.q, lo, hi, s, e)
# a kernel declared nogil lets the other threads run: the main thread's clock readings during a long call
import threading, time
from startrack.identify.stable_sort import sorted_with_order
keys = np.random.default_rng(4).random(3_000_000)
sorted_with_order(keys[:10])
span, stamps = [], []
def sort():
    t0 = time.perf_counter()
    sorted_with_order(keys)
    span.extend([t0, time.perf_counter()])
worker = threading.Thread(target=sort)
worker.start()
while worker.is_alive():
    stamps.append(time.perf_counter())
worker.join()
a, b = span[0] + 0.2 * (span[1] - span[0]), span[1] - 0.2 * (span[1] - span[0])
inside = sum(a < t < b for t in stamps)
print(json.dumps({"numba": "numba" in sys.modules, "s": s.tolist(), "e": e.tolist(), "inside": inside}))
"""

_BUILD = (
    _CALL
    + """
from startrack.compiled_build import build
build(workload=None, verbose=False)
"""
)


def _run(code, cache, **env):
    # the kernels under ``cache`` only: a STARTRACK_KERNELS_DIR or STARTRACK_JIT of the user's would point elsewhere
    base = {k: v for k, v in os.environ.items() if k not in ("STARTRACK_KERNELS_DIR", "STARTRACK_JIT")}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env=dict(base, STARTRACK_CACHE_DIR=str(cache), **env),
    )
    return json.loads(out.stdout.splitlines()[0])


def test_ahead_of_time_build_runs_without_numba_and_agrees(tmp_path):
    jit = _run(_BUILD, tmp_path)  # compiles with numba, then builds what it met
    assert jit["numba"]
    built = json.loads((tmp_path / "kernels" / "build.json").read_text())
    assert "startrack__identify__kvector__kvector_bounds_many" in built["exports"]
    aot = _run(_CALL, tmp_path)
    assert not aot["numba"], "the built module should serve the call without importing numba"
    assert jit["inside"] > 0 and aot["inside"] > 0, "a nogil kernel, built or not, must release the GIL"
    assert (aot["s"], aot["e"]) == (jit["s"], jit["e"])
    assert _run(_CALL, tmp_path, STARTRACK_JIT="1")["numba"]  # the switch back to numba
    # a build whose stamp does not match the sources is ignored
    built["stamp"] = "0" * 16
    (tmp_path / "kernels" / "build.json").write_text(json.dumps(built))
    stale = _run(_CALL, tmp_path)
    assert stale["numba"] and (stale["s"], stale["e"]) == (jit["s"], jit["e"])


_FIRST_CALLS_IN_THREADS = """
import json, sys, threading
import numpy as np
from startrack.identify.kvector import kvector_bounds_many
kv_s = np.sort(np.random.default_rng(3).random(500))
m = (kv_s[-1] - kv_s[0] + 1e-9) / 499; q = kv_s[0] - 5e-10
K = np.searchsorted(kv_s, m * np.arange(500) + q, side="right").astype(np.int32)
lo = np.linspace(0, 1, 40); hi = lo + 0.05
gate, out = threading.Barrier(8), {}
def first_call(i):
    s, e = np.empty(40, np.int64), np.empty(40, np.int64)
    gate.wait()  # the process's first kernel calls, from eight threads at once
    kvector_bounds_many(kv_s, K, m, q, lo, hi, s, e)
    out[i] = (s.tolist(), e.tolist())
threads = [threading.Thread(target=first_call, args=(i,)) for i in range(8)]
[t.start() for t in threads]; [t.join() for t in threads]
want = (np.searchsorted(kv_s, lo, "left").tolist(), np.searchsorted(kv_s, hi, "right").tolist())
print(json.dumps({"numba": "numba" in sys.modules, "same": all(v == want for v in out.values()), "n": len(out)}))
"""


def test_first_kernel_calls_from_threads_at_once_find_the_build(tmp_path):
    """The build is loaded once, under a lock: threads whose calls come while it loads wait for it (they
    saw it half loaded, as no build, and switched the process to numba: a cold database build's parts)."""
    _run(_BUILD, tmp_path)
    got = _run(_FIRST_CALLS_IN_THREADS, tmp_path)
    assert got == {"numba": False, "same": True, "n": 8}


def test_kernel_build_command_refuses_unknown_options(capsys):
    from startrack.app import kernels

    assert kernels.main(["--bogus"]) == 2
    assert "--if-stale" in capsys.readouterr().err


def test_build_stamp_follows_the_sources_not_their_paths(tmp_path, monkeypatch):
    """A copy of the same kernel sources elsewhere (a moved checkout, a git worktree) reuses the build;
    an edited kernel file makes it stale."""
    import startrack.identify.kvector as kv
    from startrack import compiled

    before = compiled._stamp()
    copy = tmp_path / "kvector.py"
    copy.write_bytes(open(kv.__file__, "rb").read())
    monkeypatch.setattr(kv, "__file__", str(copy))
    assert compiled._stamp() == before
    copy.write_bytes(copy.read_bytes() + b"\n# edited\n")
    assert compiled._stamp() != before
    # the workload too: a build made before it grew lacks the types it added
    import startrack.app.kernels as workload

    monkeypatch.undo()  # the kernel file back
    before = compiled._stamp()
    grown = tmp_path / "kernels.py"
    grown.write_bytes(open(workload.__file__, "rb").read() + b"\n# a grown workload\n")
    monkeypatch.setattr(workload, "__file__", str(grown))
    assert compiled._stamp() != before


_LINALG = """
import json, sys
import numpy as np
from startrack.compiled import _load_cython_linalg
_load_cython_linalg()
lapack = sys.modules["scipy.linalg.cython_lapack"]
loaded = {"package": "scipy.linalg" in sys.modules, "lapack": "dgesdd" in lapack.__pyx_capi__}
import numba

@numba.njit(cache=False)
def solve(a, b):
    return np.linalg.solve(a, b), np.linalg.svd(a)[1]

a = np.random.default_rng(1).random((5, 5)) + 5 * np.eye(5)
b = np.arange(5.0)
x, s = solve(a, b)
import scipy.linalg
from scipy.linalg import cython_lapack
print(json.dumps({**loaded, "x": bool(np.allclose(a @ x, b, rtol=0, atol=1e-12)),
                  "s": bool(np.allclose(s, np.linalg.svd(a, compute_uv=False), rtol=1e-13, atol=0)),
                  "same": cython_lapack is sys.modules["scipy.linalg.cython_lapack"]}))
"""


def test_cython_lapack_loads_without_scipy_linalg(tmp_path):
    """Compiled code's LAPACK comes from scipy's Cython module loaded alone: no scipy.linalg package at
    start-up, the same answers as numpy's LAPACK, and a later ``import scipy.linalg`` is unaffected."""
    got = _run(_LINALG, tmp_path)
    assert got == {"package": False, "lapack": True, "x": True, "s": True, "same": True}


def test_kernels_calling_blas_or_lapack_are_found_in_their_source():
    """The build marks the kernels whose source (or a kernel they call) uses np.linalg, np.dot or ``@``:
    before their first call scipy's Cython LAPACK is loaded alone; a centroid-only process loads no scipy."""
    from startrack import compiled, compiled_build
    from startrack.identify import kvector, pyramid_kernels

    compiled._kernel_modules()
    assert compiled_build._calls_linalg(pyramid_kernels._wahba_fit)  # np.linalg.svd
    assert not compiled_build._calls_linalg(kvector.kvector_bounds_many)
    calls = {k.__module__ for k in compiled._KERNELS if compiled_build._calls_linalg(k)}
    assert not {m for m in calls if m.startswith("startrack.centroid")}
    assert compiled_build._calls_linalg(_outer_kernel)  # through the kernel it calls
    assert not compiled_build._calls_linalg(_plain_kernel)


def _inner(a):
    return np.linalg.det(a)


def _outer(a):
    return _inner_kernel(a) + 1.0


def _plain(a):
    return a.sum()  # "np.linalg" in a comment or a string is not a call


_inner_kernel, _outer_kernel, _plain_kernel = (Kernel(f, {}) for f in (_inner, _outer, _plain))
for _k in (_inner_kernel, _outer_kernel, _plain_kernel):
    _KERNELS.remove(_k)  # not kernels of the package


def test_a_linalg_kernel_loads_the_cython_modules_on_its_first_call(monkeypatch):
    from startrack import compiled

    loads = []
    monkeypatch.setattr(compiled, "_load_cython_linalg", lambda: loads.append(1))
    k = compiled.Kernel(lambda a: a + 1, {})
    compiled._KERNELS.remove(k)  # not a kernel of the package
    key = (compiled._F8,)
    k._aot[key] = compiled._linalg_first(k, key, lambda a: a * 2.0)
    assert k._aot[key](3.0) == 6.0 and loads == [1]
    assert k._aot[key](4.0) == 8.0 and loads == [1]  # the built function itself from then on


def test_a_kernel_declared_after_the_build_loaded_takes_its_built_functions(monkeypatch):
    """A process loads the build at its first kernel call and imports the other kernel modules later
    (a centroid-only process never imports identify's or calibrate's): their kernels take the built
    functions when declared; the stamp is the same before and after they are imported."""
    import types

    from startrack import compiled

    def _late(a):
        return a

    name = f"{__name__}._late"
    export = name.replace(".", "__")
    built = types.SimpleNamespace(**{f"{export}__0": lambda a: a * 3.0})
    monkeypatch.setattr(compiled, "_AOT", built)
    monkeypatch.setattr(compiled, "_JIT_ON", False)  # an earlier test of this process may have switched
    monkeypatch.setattr(
        compiled, "_BUILT", {"module": built, "exports": {export: {"float64": f"{export}__0"}}, "linalg": set()}
    )
    k = compiled.Kernel(_late, {})
    compiled._KERNELS.remove(k)
    assert k(2.0) == 6.0  # the built function, not numba


@pytest.mark.parametrize("value", _arrays())
def test_a_call_finds_the_built_function_of_its_argument_types(monkeypatch, value):
    """:meth:`Kernel.__call__` makes the arrays' keys inline: the functions it finds are those built for
    numba's types of the arguments, and an array of any other type finds none (numba compiles it)."""
    import numba

    from startrack import compiled

    monkeypatch.setattr(compiled, "_JIT_ON", False)
    k = compiled.Kernel(lambda a, b, c: None, {})
    compiled._KERNELS.remove(k)
    texts = [_type_key(numba.typeof(x)) for x in (value, 2.5, np.zeros(3))]
    k._aot[tuple(_key_of_text(t) for t in texts)] = lambda a, b, c: ("built", a.shape, b)
    k._dispatcher = lambda *args: "numba"
    assert k(value, 2.5, np.zeros(3)) == ("built", value.shape, 2.5)
    others = [value.astype(np.complex128), value.astype(">f8"), np.zeros(value.shape + (1,), value.dtype)]
    if value.ndim > 1 and min(value.shape) > 1:  # (a dimension of one leaves both C and F)
        others.append(value.T if value.flags.c_contiguous else value.copy(order="C"))
    if value.flags.writeable:
        others.append(value.copy())
        others[-1].flags.writeable = False
    for other in others:
        assert k(other, 2.5, np.zeros(3)) == "numba"
    assert k(value, 2, np.zeros(3)) == "numba"  # an int where the build has a float


_STAMP_WITHOUT_IMPORTS = """
import json, sys
from startrack import compiled
before = compiled._stamp(); loaded = [m for m in compiled.KERNEL_MODULES if m in sys.modules]
compiled._kernel_modules()
same = before == compiled._stamp()
print(json.dumps({"loaded": loaded, "same": same, "calibrate": "startrack.calibrate" in sys.modules}))
"""


def test_stamp_is_found_without_importing_the_kernel_modules(tmp_path):
    got = _run(_STAMP_WITHOUT_IMPORTS, tmp_path)
    assert got == {"loaded": [], "same": True, "calibrate": True}
