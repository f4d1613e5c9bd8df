"""Seeing a run: Rerun recordings (saved or live) and the paper's figures with a summary.

Modules: `errors` (`VizError`), `inputs` (the frozen `SceneInfo` + `VizInputs` every view is
built from, and how to make them from a run), `columns` (run series → Rerun columns),
`blueprint` (the default layout), `rerun_view` (a whole recording from a run),
`live` (an observer that streams a run while it flies), `figures` (PNG figures after the
paper's Figs. 1a, 4–9), `report` (figures + a Markdown summary beside the paper's numbers),
`cli` (`mqs report`, `mqs view`).

A log reader only has to produce a `VizInputs` to get the same recording and figures.
"""

from gcs.viz.errors import VizError

__all__ = ["SceneInfo", "VizError", "VizInputs", "inputs_from_run", "scene_from_scenario"]


def __getattr__(name: str) -> object:
    # `inputs` pulls in the engine (and numba): load it on first use, not for every `mqs` command
    if name in __all__:
        from gcs.viz import inputs

        return getattr(inputs, name)
    raise AttributeError(f"module 'gcs.viz' has no attribute {name!r}")
