"""startrack: star tracker simulator and calibration tool.

The Python API (docs/api.md) is exported here and loaded on first use (PEP 562), so that
``import startrack`` imports no numerical library::

    import startrack
    sim = startrack.simulate("demo", frames=1)
    res = startrack.identify_image(sim.frames[0].image, camera=sim.nominal)

Subpackages: ``startrack.render``, ``startrack.centroid``, ``startrack.identify``,
``startrack.calibrate``; core modules ``catalog``, ``camera``, ``attitude``,
``scene``, ``frames``; the application layer in ``app`` (see docs/architecture.md), the command
line in ``cli`` and the API in ``api``.
"""

__version__ = "0.1.0"

_LAZY = {
    "identify_image": "startrack.api",
    "identify_centroids": "startrack.api",
    "calibrate_folder": "startrack.api",
    "simulate": "startrack.api",
    "IdentifyResult": "startrack.api",
    "Attitude": "startrack.api",
    "Star": "startrack.api",
    "Simulation": "startrack.api",
    "clear_cache": "startrack.api",
    "SolverConfig": "startrack.app.solver",
    "FrameResult": "startrack.app.solver",
    "Camera": "startrack.camera",
    "Scene": "startrack.scene",
    "load_scene": "startrack.scene",
}
"""Exported name → the module that defines it (imported on first access)."""

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'startrack' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
