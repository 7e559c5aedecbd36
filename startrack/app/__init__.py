"""The application layer: services built on the stages, used by the CLI and the benchmarks.

- :mod:`startrack.app.databases` — identification databases shared between solvers
- :mod:`startrack.app.solver` — the identification service (centroid → identify → extend/audit →
  acceptance → attitude)
- :mod:`startrack.app.output` — the identify JSON object of a frame
- :mod:`startrack.app.truth` — scoring against a simulate truth record
- :mod:`startrack.app.calibrate_folder` — the calibrate-a-folder workflow (returns data)
- :mod:`startrack.app.viz` — rerun logging
- :mod:`startrack.app.peers` and :mod:`startrack.app.evaluate` — peers' adapters and evaluation

Nothing here is imported by ``import startrack``; see docs/architecture.md for the layers.
"""
