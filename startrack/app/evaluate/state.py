"""Per-process state of an evaluation: solvers, renderers and scene parts, built once per worker process.

Solvers of scenes with the same catalogue and nominal camera share their
databases through one :class:`startrack.app.databases.DatabaseStore` per process.
"""

from __future__ import annotations

import numpy as np

from startrack.app.evaluate.config import ALGORITHMS, PAPER_PYRAMID_CHECKS, PAPER_RULE_ALGORITHMS

_STATE: dict = {}


def databases():
    """This process's :class:`~startrack.app.databases.DatabaseStore` (one for every solver)."""
    from startrack.app.databases import DatabaseStore

    if "databases" not in _STATE:
        _STATE["databases"] = DatabaseStore()
    return _STATE["databases"]


def solver_for(scene, algorithm: str, sigma_arcsec: float | None = None, extend: bool = False):
    """The cached :class:`startrack.app.solver.Solver` of ``scene`` for ``algorithm`` (in this process)."""
    # asked once per run and algorithm: the last scene object asked about under its name is remembered
    # (the same object: the same solver) before the key of what the solver is made of is composed
    # (~0.15 ms); a worker gets a new copy of the scene with each chunk, which replaces the entry
    fast = ("solver-of", scene.source, scene.name, algorithm, sigma_arcsec, bool(extend))
    if fast in _STATE and _STATE[fast][0] is scene:
        return _STATE[fast][1]
    solver = _solver_for(scene, algorithm, sigma_arcsec, extend)
    _STATE[fast] = (scene, solver)
    return solver


def _solver_for(scene, algorithm: str, sigma_arcsec: float | None, extend: bool):
    from startrack.app.solver import Solver, SolverConfig

    sigma = float(scene.assumed_sigma_arcsec if sigma_arcsec is None else sigma_arcsec)
    if algorithm == "pyramid-paper":
        algorithm = "pyramid"  # the same solver; identify_with applies the paper's checks
    method, improved = ALGORITHMS[algorithm]
    cfg = SolverConfig(
        method=method,
        sigma_arcsec=sigma,
        mag_limit=float(scene.catalog.mag_limit),
        n_sigma=float(scene.identify.epsilon_factor),
        improved=improved,
        epoch_jyear=float(scene.catalog.epoch_jyear),
        extend=bool(extend),
        time_budget_ms=None,  # results must not depend on the machine's load
        # the paper's NDSIA is reproduced as the paper specifies it, without our false-match
        # test (every answer startrack gives a user passes it; see docs/architecture.md)
        acceptance=algorithm not in PAPER_RULE_ALGORITHMS,
    )
    camera = scene.nominal_camera()
    # keyed by what the solver is made of, not the scene's name: a scene changed in code
    # (Scene.with_section) keeps its source and name
    key = (
        "solver",
        repr(cfg),
        camera.lensmodel,
        tuple(map(float, camera.intrinsics)),
        camera.width_px,
        camera.height_px,
    )
    if key not in _STATE:
        _STATE[key] = Solver(camera, cfg, databases=databases())
    return _STATE[key]


def identify_with(algorithm: str, solver, vectors_cam):
    """Identify unit vectors with ``algorithm`` using ``solver`` (from :func:`solver_for`)."""
    if algorithm == "pyramid-paper":
        from startrack.identify.pyramid import identify_pyramid

        return identify_pyramid(
            vectors_cam,
            solver.pyramid_db,
            sigma_arcsec=solver.sigma_arcsec,
            n_sigma=solver.config.n_sigma,
            **PAPER_PYRAMID_CHECKS,
        )
    return solver.identify_vectors(vectors_cam)


def identify_pixels(algorithm: str, solver, x, y, flux, sigma_px=None):
    """Identify centroids (brightest first): ``(x, y, Identification)`` aligned with the returned x, y.

    ``sigma_px`` (one per centroid, px per axis): the centroider's σ, the weights of the solver's
    final fit and its attitude covariance (as ``startrack identify``); None: the solver's stated σ.
    """
    if algorithm == "pyramid-paper":
        n = min(x.size, solver.config.max_stars)
        ident = identify_with(algorithm, solver, solver.camera.unproject(np.column_stack([x[:n], y[:n]])))
        ident.hip = np.concatenate([ident.hip, np.full(x.size - n, -1, np.int64)])
        return x, y, ident
    res = solver.identify_centroids(x, y, flux, sigma_px=sigma_px)
    return res.x_px, res.y_px, res.identification


def guarded(identify, algorithm: str, n: int):
    """``(identification, {})``, or a failed identification and ``{"error": text}`` when it raised.

    An exception in one run is recorded (and counted in the summary) instead of
    ending a long evaluation.
    """
    from startrack.identify.result import Identification

    try:
        return identify(), {}
    except Exception as exc:  # noqa: BLE001 - reported in the record and the summary
        text = f"{type(exc).__name__}: {exc}"[:300]
        return Identification.failed(algorithm, n, text), {"error": text}


def scene_parts(scene) -> dict:
    """The scene's catalogue and its nominal and actual cameras (built once)."""
    key = ("parts", scene.source, scene.name)
    if key not in _STATE:
        _STATE[key] = {
            "catalog": scene.load_catalog(),
            "nominal": scene.nominal_camera(),
            "actual": scene.actual_camera(),
        }
    return _STATE[key]


def renderer(scene):
    """The scene's :class:`startrack.render.Renderer` (built once)."""
    key = ("renderer", scene.source, scene.name)
    if key not in _STATE:
        from startrack.render import Renderer

        _STATE[key] = Renderer(scene)
    return _STATE[key]


def once(key, build) -> None:
    """Call ``build()`` the first time ``key`` is seen in this process (a worker's warm-up, kept for its later tasks).

    A Dask worker runs many chunks in one process: its solvers, databases and compiled
    kernels, cached here, are built by the first chunk only.
    """
    if key not in _STATE:
        build()
        _STATE[key] = True


#: environment of worker processes: one BLAS/OpenMP thread each (as Dask's nanny sets for its workers)
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def limit_blas_threads():
    """Limit this process's BLAS to one thread (for good, in a worker); the ``threadpoolctl`` limiter or None.

    The numbers of a run depend on the BLAS thread count at the last-digit level (a
    threaded reduction sums in another order), amplified in ill-conditioned bounds; so
    every evaluation computes with one BLAS thread per process, whatever runs it. Needs
    ``threadpoolctl``; without it, returns None and the process keeps its threads (worker
    processes still get one thread from :data:`SINGLE_THREAD_ENV`).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return None
    return threadpool_limits(limits=1, user_api="blas")
