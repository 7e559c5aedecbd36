"""startrack: star tracker simulator and calibration tool.

Subpackages: ``startrack.render``, ``startrack.centroid``, ``startrack.identify``,
``startrack.calibrate``; core modules ``catalog``, ``camera``, ``attitude``,
``scene``, ``frames``; the application layer in ``app`` (see docs/architecture.md) and the command line in ``cli``.
"""
__version__ = "0.1.0"
