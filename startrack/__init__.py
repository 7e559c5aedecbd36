"""startrack: star tracker simulator and calibration tool.

Subpackages: ``startrack.render``, ``startrack.centroid``, ``startrack.identify``,
``startrack.calibrate``; core modules ``catalog``, ``camera``, ``attitude``,
``scene``, ``frames``; orchestration in ``pipeline``, ``evaluate``, ``viz`` and ``cli``.
"""
__version__ = "0.1.0"
