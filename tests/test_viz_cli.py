"""`mqs report` flies a short scenario and writes its report; the live-view options build a
LiveView that saves what it streams."""

import argparse
import json
import re

import numpy as np
import pytest
from rerun.chunk import RrdReader

from gcs.scenario import load_scenario
from gcs.viz import entities as ent
from gcs.viz.cli import add_view_args, live_view_from_args, register
from gcs.viz.figures import FIGURES


def short_scenario(tmp_path, total_time_s=2.0):
    """The embedded scenario with a 3.6 m straight path and a fixed total time."""
    text = load_scenario(None).text
    text = re.sub(r"(?m)^goal_m = .*$", "goal_m = [3.0, 2.0, 10.0]", text)
    text = re.sub(r"(?m)^# total_time_s = .*$", f"total_time_s = {total_time_s}", text)
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def parser():
    p = argparse.ArgumentParser(prog="mqs")
    register(p.add_subparsers(dest="command"))
    return p


def test_mqs_report_writes_figures_summary_and_recording(tmp_path, capsys):
    scen = short_scenario(tmp_path)
    out = tmp_path / "rep"
    args = parser().parse_args(
        ["report", "--scenario", str(scen), "--out", str(out), "--rrd", str(tmp_path / "r.rrd")]
    )
    status = args.handler(args)
    summary = json.loads((out / "summary.json").read_text())
    assert status == (0 if summary["feasible"] else 1)
    assert summary["total_time_s"] == 2.0
    # T and the scenario's tail after it, flown and checked too (#21 item 1)
    sc = load_scenario(scen)
    assert summary["steps"] == 201 + round(sc.safety.settle_s / sc.dt_s) == 714
    for stem in FIGURES:
        assert (out / f"{stem}.png").stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "summary.md" in printed and "r.rrd" in printed
    assert len(RrdReader(tmp_path / "r.rrd").recordings()) == 1


def test_report_rejects_a_recording_path_without_rrd(tmp_path):
    from gcs.viz.errors import VizError

    args = parser().parse_args(["report", "--out", str(tmp_path), "--rrd", "x.mcap"])
    with pytest.raises(VizError, match=r"must end in \.rrd"):
        args.handler(args)


def test_no_view_option_means_no_live_view(tmp_path):
    p = argparse.ArgumentParser()
    add_view_args(p)
    args = p.parse_args([])
    assert live_view_from_args(args, None, None, None) is None
    with pytest.raises(SystemExit):
        p.parse_args(["--view", "--serve"])
    with pytest.raises(SystemExit):
        p.parse_args(["--grpc-port", "70000"])


def test_leader_paths_follow_the_trajectory():
    from gcs.planning.trajectory import build_leader_trajectory

    sc = load_scenario(None)
    wp = np.array([[0.0, 0.0, 10.0], [4.0, 3.0, 10.0]])
    traj = build_leader_trajectory(wp, 5.0, np.asarray(sc.ref_xy_m)[:3])
    paths = traj.leader_paths_m(11)
    assert paths.shape == (11, 3, 3)
    ref = np.column_stack([np.asarray(sc.ref_xy_m)[:3], np.zeros(3)])
    assert np.allclose(paths[0], ref + wp[0])
    assert np.allclose(paths[-1], ref + wp[1])
    assert ent.LEADER_PATHS.startswith(ent.WORLD)


def test_certificate_series_equals_the_safety_monitors_margin():
    from gcs.planning.trajectory import build_leader_trajectory, heading_q
    from gcs.safety import certificate_margin_m
    from gcs.viz.cli import certificate_series

    sc = load_scenario(None)
    wp = np.array([[0.0, 0.0, 10.0], [4.0, 3.0, 10.0], [8.0, -1.0, 10.0]])
    traj = build_leader_trajectory(wp, 6.0, np.asarray(sc.ref_xy_m)[:3], heading_q(wp))
    t = np.linspace(0.0, 6.0, 25)
    got = certificate_series(traj, 1.84)(t)
    want = [certificate_margin_m(traj.q_of_t(x), 1.84) for x in t]
    assert np.allclose(got, want, rtol=1e-12)
