"""Dask clusters for startrack: connect (or start a local one), and identify a folder of frames on a cluster.

Dask (``dask`` and ``distributed``) is optional: it is imported only here, when a
scheduler is asked for, and a missing install is a :class:`DaskUnavailable` error
naming the extra (``pip install 'startrack[distributed]'`` or ``scripts/setup.sh``).

What is shipped to workers: the function of a task and its arguments (pickled by
``cloudpickle``). Workers import ``startrack`` themselves, so every worker needs the
same startrack (and catalogue package) installed; the catalogue and the identification
databases are built (or read from the on-disk cache, :func:`startrack.io_util.cache_dir`)
once per worker process and kept for its later tasks. Images are read by the workers
from their paths: a folder identified on a cluster must be visible at the same path on
every worker (a shared file system). See ``docs/scale.md``.
"""

from __future__ import annotations

import logging
import re
from contextlib import contextmanager
from pathlib import Path

DASK_EXTRA_HINT = (
    "install the distributed extra: pip install 'startrack[distributed]' (or scripts/setup.sh), "
    "which installs dask and distributed"
)
#: how long a connection to a scheduler may take before it is reported unreachable (s)
DEFAULT_TIMEOUT_S = 10.0
#: how long a scheduler may have no worker before the run is abandoned (s)
DEFAULT_WORKER_WAIT_S = 60.0
#: retries of a task whose worker died or that raised (Dask's ``retries=``)
TASK_RETRIES = 2
_ADDRESS = re.compile(r"^(tcp|tls|ws|wss|ucx|inproc)://[^\s/]+(:\d+)?/?$")


class DaskUnavailable(ImportError):
    """Dask is not installed (the message says how to install it)."""


class SchedulerError(RuntimeError):
    """A scheduler that cannot be reached, has no worker, or a badly written address."""


def require_distributed():
    """The ``distributed`` module, or :class:`DaskUnavailable` naming the extra to install."""
    try:
        import distributed
    except ImportError as exc:
        raise DaskUnavailable(
            f"a Dask scheduler needs dask.distributed, which is not installed: {DASK_EXTRA_HINT}"
        ) from exc
    return distributed


def check_address(scheduler: str) -> str:
    """``scheduler`` if it is ``"local"`` or a Dask address like ``tcp://HOST:PORT``; else :class:`SchedulerError`."""
    s = str(scheduler).strip()
    if s == "local" or _ADDRESS.match(s):
        return s
    raise SchedulerError(
        f"--scheduler {scheduler!r}: expected 'local' or a Dask scheduler address like tcp://HOST:8786"
    )


@contextmanager
def dask_client(
    scheduler, workers: int = 1, timeout_s: float = DEFAULT_TIMEOUT_S, worker_wait_s: float = DEFAULT_WORKER_WAIT_S
):
    """A ``distributed.Client`` for the block; closed (with the cluster it started) afterwards.

    Parameters
    ----------
    scheduler : str or distributed.Client
        ``"local"``: start a ``LocalCluster`` of ``workers`` worker processes with one thread
        each and no dashboard; ``tcp://HOST:PORT``: connect to a running scheduler; a
        ``Client``: use it as it is (not closed).
    workers : int
        Worker processes of a local cluster.
    timeout_s : float
        Time allowed for the connection (s); an unreachable scheduler is a :class:`SchedulerError`
        raised before any work.
    worker_wait_s : float
        Time allowed for a remote scheduler to have at least one worker (s).
    """
    distributed = require_distributed()
    if isinstance(scheduler, distributed.Client):
        yield scheduler
        return
    address = check_address(scheduler)
    cluster = None
    if address == "local":
        cluster = local_cluster(int(workers))
        client = distributed.Client(cluster, timeout=f"{timeout_s}s")
    else:
        client = _connect(distributed, address, timeout_s)
    try:
        if cluster is None:
            _wait_for_workers(client, address, worker_wait_s)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def local_cluster(workers: int):
    """A LocalCluster on loopback: ``workers`` processes of one thread, no dashboard.

    The scheduler's small HTTP endpoint (health, metrics) listens on 127.0.0.1 too; its
    "port 8787 is already in use" notice (another cluster on this machine) is silenced.
    """
    import warnings

    distributed = require_distributed()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        return distributed.LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )


def _connect(distributed, address: str, timeout_s: float):
    try:
        return distributed.Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError) as exc:
        raise SchedulerError(
            f"cannot reach the Dask scheduler at {address} within {timeout_s:g} s ({exc}); is "
            f"`dask scheduler` running there (see docs/scale.md)?"
        ) from None


def _wait_for_workers(client, address: str, wait_s: float) -> None:
    try:
        client.wait_for_workers(1, timeout=wait_s)
    except TimeoutError:
        client.close()
        raise SchedulerError(
            f"the Dask scheduler at {address} has no worker after {wait_s:g} s; start some with `dask worker {address}`"
        ) from None


def progress_bar(total: int, desc: str, unit: str, enabled: bool):
    """A tqdm bar on the client (disabled when ``enabled`` is false)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, smoothing=0.05)


# ---- identify a folder on a cluster -----------------------------------------------------------
_SOLVERS: dict = {}


def _worker_solver(camera_path: str, config):
    """The :class:`~startrack.app.solver.Solver` of this worker process for (camera, config), built once."""
    from startrack.app.solver import Solver
    from startrack.camera import Camera

    key = (str(camera_path), repr(config))
    if key not in _SOLVERS:
        _SOLVERS[key] = Solver(Camera.read(camera_path), config)
    return _SOLVERS[key]


def identify_paths(paths, camera_path: str, config) -> list[dict]:
    """Identify images (on the worker that runs this): their identify JSON objects, in order.

    An unreadable image or one whose size does not match the camera gives an object with
    ``status`` ``"error"`` and the message, like ``startrack identify`` does for one image.
    """
    from startrack.app.output import frame_result_to_dict

    solver = _worker_solver(camera_path, config)
    out = []
    for p in paths:
        try:
            out.append(frame_result_to_dict(solver.identify_image(p, name=str(p)), config))
        except (OSError, ValueError) as exc:
            out.append({"image": str(p), "status": "error", "reason": str(exc)})
    return out


def _chunks(items: list, size: int) -> list[list]:
    return [items[i : i + size] for i in range(0, len(items), size)]


def identify_folder_distributed(
    paths,
    camera_path,
    config=None,
    scheduler="local",
    *,
    workers: int = 2,
    chunk_size: int = 16,
    ordered: bool = True,
    progress: bool = False,
    timeout_s: float = DEFAULT_TIMEOUT_S,
):
    """Identify many images on a Dask cluster: an iterator of their identify JSON objects.

    Parameters
    ----------
    paths : sequence of path
        Images, readable at these paths on every worker.
    camera_path : path
        The nominal ``.cameramodel`` (read by each worker).
    config : SolverConfig, optional
        Identification settings (default ``SolverConfig()``); one Solver per worker process
        is built from them and kept for the worker's later chunks.
    scheduler : str or distributed.Client
        ``"local"``, ``tcp://HOST:PORT`` or a client (see :func:`dask_client`).
    workers : int
        Worker processes of a local cluster.
    chunk_size : int
        Images per task (amortises the per-task overhead, a few ms).
    ordered : bool
        Yield in the order of ``paths`` (True) or as chunks complete (False).

    Yields
    ------
    dict
        One object per image (:func:`startrack.app.output.frame_result_to_dict` with ``config``, or
        ``{"image", "status": "error", "reason"}`` for an unreadable image).
    """
    from startrack.app.solver import SolverConfig

    paths = [str(Path(p)) for p in paths]
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    config = config or SolverConfig()
    camera_path = str(Path(camera_path).resolve())
    with dask_client(scheduler, workers, timeout_s) as client:
        yield from _identify_on(client, _chunks(paths, chunk_size), camera_path, config, ordered, progress)


def _identify_on(client, chunks, camera_path, config, ordered: bool, progress: bool):
    distributed = require_distributed()
    futs = [client.submit(identify_paths, c, camera_path, config, retries=TASK_RETRIES, pure=False) for c in chunks]
    index = {f.key: i for i, f in enumerate(futs)}
    try:
        with progress_bar(sum(len(c) for c in chunks), "identify", "frame", progress) as bar:
            if ordered:
                for f in futs:
                    objs = f.result()
                    bar.update(len(objs))
                    f.release()
                    yield from objs
            else:
                for f in distributed.as_completed(futs):
                    objs = f.result()
                    bar.update(len(objs))
                    futs[index[f.key]] = None
                    yield from objs
    finally:
        client.cancel([f for f in futs if f is not None])


def identify_map_distributed(client, camera_path, config, chunk_size: int = 16):
    """An ``identify_map(paths)`` hook for a folder workflow (calibrate's identification phase), on ``client``.

    ``identify_map(paths)`` yields, in the order of ``paths``, each image's
    :class:`~startrack.app.solver.FrameResult` (centroids and identification, without
    pixels) or the ``OSError`` / ``ValueError`` / ``MemoryError`` that stopped it (an
    unreadable image), so that a local fit can use the results.
    """
    camera_path = str(Path(camera_path).resolve())

    def identify_map(paths):
        chunks = _chunks([str(p) for p in paths], chunk_size)
        futs = [client.submit(_results_of, c, camera_path, config, retries=TASK_RETRIES, pure=False) for c in chunks]
        try:
            for f in futs:
                yield from f.result()
                f.release()
        finally:
            _cancel_quietly(client, futs)

    return identify_map


def _cancel_quietly(client, futs) -> None:
    """Cancel what is left; a generator closed after its client (garbage-collected late) has nothing to cancel."""
    try:
        client.cancel(futs)
    except RuntimeError:  # "IOLoop is closed": the client and its tasks are gone already
        pass


def _results_of(paths, camera_path: str, config) -> list:
    """``FrameResult``, or the exception that stopped it, of each image (worker side)."""
    solver = _worker_solver(camera_path, config)
    out = []
    for p in paths:
        try:
            res = solver.identify_image(p, name=Path(p).name)
            res.image = None
            out.append(res)
        except (OSError, ValueError, MemoryError) as exc:
            out.append(exc)
    return out


__all__ = [
    "DaskUnavailable",
    "SchedulerError",
    "require_distributed",
    "check_address",
    "dask_client",
    "local_cluster",
    "identify_folder_distributed",
    "identify_paths",
    "identify_map_distributed",
    "DASK_EXTRA_HINT",
]
