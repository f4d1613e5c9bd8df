"""The Foxglove layout of a run, built with the SDK's layout API (`foxglove.layouts`).

A 3D panel with the swarm (true agents, estimates, desired formation, plan, obstacles, the
body frames) beside four plots of `/foxglove/metrics`: tracking error against δ, estimation
error, rotor speed against ω_max, and the certificate σ_min(Q)·d_min against 2(δ + ε). The
shipped `layout.json` is `layout_json()`, checked by a test; docs/foxglove.md says how to
import it.
"""

from __future__ import annotations

import json
from pathlib import Path

from foxglove import layouts as fl

from gcs.logbook import topics

LAYOUT_FILE = Path(__file__).with_name("layout.json")

_SCENE = (
    topics.FOXGLOVE_AGENTS,
    topics.FOXGLOVE_ESTIMATE,
    topics.FOXGLOVE_DESIRED,
    topics.FOXGLOVE_PLAN,
    topics.FOXGLOVE_OBSTACLES,
)
# (panel title, [(metrics field, label, colour)]): what each plot shows, limit beside value
PLOTS = (
    (
        "Tracking error vs δ (m)",
        [("max_tracking_error_m", "max ‖r − r_d‖", "#1f77b4"), ("delta_m", "δ", "#d62728")],
    ),
    ("Estimation error (m)", [("max_estimation_error_m", "max ‖r̂ − r‖", "#ff7f0e")]),
    (
        "Rotor speed vs ω_max (rad/s)",
        [
            ("swarm_max_rotor_speed_rad_s", "max ω_r", "#2ca02c"),
            ("omega_max_rad_s", "ω_max", "#d62728"),
        ],
    ),
    (
        "Certificate (m)",
        [
            ("certificate_m", "σ_min(Q)·d_min", "#9467bd"),
            ("certificate_limit_m", "2(δ + ε)", "#d62728"),
            ("min_separation_m", "min pairwise distance", "#8c564b"),
        ],
    ),
)


def _plot(title: str, series: list[tuple[str, str, str]]) -> fl.PlotPanel:
    paths = [
        fl.PlotSeries(
            value=f"{topics.FOXGLOVE_METRICS}.{field}",
            label=label,
            color=colour,
            enabled=True,
            timestamp_method="receiveTime",
        )
        for field, label, colour in series
    ]
    config = fl.PlotConfig(
        paths=paths,
        show_legend=True,
        legend_display="floating",
        is_synced=True,
        x_axis_val="timestamp",
    )
    return fl.PlotPanel(title=title, config=config)


def swarm_layout() -> fl.Layout:
    """The layout: the 3D panel (world frame, ENU) on the left, the plots stacked right."""
    scene_topics: dict = {t: fl.BaseRendererSceneUpdateTopicSettings(visible=True) for t in _SCENE}
    scene_topics[topics.FOXGLOVE_POSES_TRUE] = fl.BaseRendererPosesTopicSettings(visible=False)
    scene_topics[topics.FOXGLOVE_POSES_ESTIMATE] = fl.BaseRendererPosesTopicSettings(visible=False)
    three_d = fl.ThreeDeePanel(
        title="Swarm (world ENU)",
        config=fl.ThreeDeeConfig(
            topics=scene_topics,
            follow_tf="world",
            follow_mode="follow-none",
            camera_state=fl.ThreeDeeCameraState(
                distance=120.0, perspective=True, phi=55.0, theta_offset=45.0
            ),
        ),
    )
    plots = fl.SplitContainer(
        direction="column", items=[fl.SplitItem(content=_plot(t, s)) for t, s in PLOTS]
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=three_d),
                fl.SplitItem(proportion=2, content=plots),
            ],
        )
    )


def layout_json() -> str:
    """The layout as the JSON file Foxglove imports (Layouts → Import from file)."""
    text = json.dumps(json.loads(swarm_layout().to_json()), indent=2, ensure_ascii=False)
    return text + "\n"
