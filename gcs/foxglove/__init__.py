"""Foxglove: a run in Foxglove's 3D panel and plots, from its log or live.

Modules: `scene` (the SDK's typed messages of a run's scene and steps, and the metrics record
the layout plots; one set of builders for the log and the live server), `live` (`mqs run
--foxglove`: the SDK's WebSocket server), `layout.json` (the panel layout, docs/foxglove.md).
The log writer draws through `gcs.logbook.foxglove`.
"""
