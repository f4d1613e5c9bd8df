"""The default Rerun layout: the 3-D scene on the left, the safety time series on the right.

The user arranges nothing: the 3-D view shows `world/**`, and the right column stacks
tracking error against δ, estimation error, the certificate σ_min(Q)·d_min against 2(δ + ε),
and a tab pair with rotor speeds against ω_max and attitude.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from gcs.viz import entities as ent


def default_blueprint() -> rrb.Blueprint:
    """Blueprint of an mqs recording (entity paths of `gcs.viz.entities`)."""
    scene = rrb.Spatial3DView(origin=ent.WORLD, name="Swarm (ENU, m)")
    plots = rrb.Vertical(
        rrb.TimeSeriesView(origin=ent.TRACKING, name="Tracking error ‖r − r_d‖ (m) vs δ"),
        rrb.TimeSeriesView(origin=ent.ESTIMATION, name="Estimation error ‖r̂ − r‖ (m)"),
        rrb.TimeSeriesView(origin=ent.CERTIFICATE, name="σ_min(Q)·d_min vs 2(δ + ε) (m)"),
        rrb.Tabs(
            rrb.TimeSeriesView(origin=ent.ROTORS, name="Rotor speed (rad/s) vs ω_max"),
            rrb.TimeSeriesView(origin=ent.ATTITUDE, name="Roll, pitch, yaw (deg)"),
        ),
    )
    return rrb.Blueprint(
        rrb.Horizontal(scene, plots, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=ent.SIM_TIME),
    )
