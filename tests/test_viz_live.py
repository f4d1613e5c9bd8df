"""Live viewing sends, block by block, exactly what a whole-run recording holds."""

import argparse

import numpy as np
import pytest
from test_viz_recording import read_rrd
from test_viz_synthetic import synthetic_inputs

from gcs.engine import StepData
from gcs.fusion import FusionOutput
from gcs.mission import plan_mission
from gcs.planning.plan import plan_for_time
from gcs.scenario import load_scenario
from gcs.viz import entities as ent
from gcs.viz.columns import ViewOptions
from gcs.viz.errors import VizError
from gcs.viz.live import LiveMode, LiveView, open_live_stream
from gcs.viz.rerun_view import save_recording
from vehicle_sim.state import EULER, STATE_DIM


def step_data(inputs, k: int) -> StepData:
    """The StepData an engine would hand observers at step k of the synthetic run."""
    s = inputs.series
    n = inputs.scene.n_agents
    estimate = np.zeros((3, 4, n))
    estimate[:, 0, :] = s.pos_est_m[k].T
    p_diag = np.ones((3, 4, n))
    p_diag[:, 0, :] = inputs.pos_std_m[k].T ** 2
    state = np.zeros((n, STATE_DIM))
    state[:, :3] = s.pos_true_m[k]
    state[:, EULER] = s.euler_rad[k]
    truth = np.zeros((n, 4, 3))
    truth[:, 0, :] = s.pos_true_m[k]
    fusion = FusionOutput(
        step=k,
        t_s=float(s.t_s[k]),
        estimate=estimate,
        p_diag=p_diag,
        ref=np.zeros((n, 5, 3)),
        fb_pos_m=s.pos_est_m[k],
        fb_vel_m_s=np.zeros((n, 3)),
        lead=np.zeros((3, 5, 3)),
    )
    return StepData(
        k, float(s.t_s[k]), {}, fusion, truth, state, s.rotor_speed_rad_s[k], s.pos_desired_m[k]
    )


OPT = ViewOptions(scene_stride_steps=4, trail_stride_steps=10, trail_window_s=0.5)


@pytest.mark.parametrize("block_steps", [1, 7, 50, 1000])
def test_live_blocks_equal_the_whole_recording(tmp_path, block_steps):
    inputs = synthetic_inputs(total_time_s=1.5)
    whole, _ = read_rrd(save_recording(inputs, tmp_path / "whole.rrd", options=OPT))
    rec, uri = open_live_stream(LiveMode.FILE, rrd_path=tmp_path / "live.rrd")
    assert uri is None
    d_min = inputs.scene.d_min_m
    with LiveView(
        rec,
        inputs.scene,
        certificate_fn=lambda t: np.full(len(t), d_min),
        options=OPT,
        block_steps=block_steps,
    ) as view:
        for k in range(inputs.n_steps):
            view.on_step(step_data(inputs, k))
    rec.disconnect()
    assert view.steps_seen == inputs.n_steps
    live, _ = read_rrd(tmp_path / "live.rrd")
    for entity, cols in whole.items():
        if entity in (ent.DELTA, ent.OMEGA_MAX, ent.CERTIFICATE_LIMIT):
            # a constant: two rows per block instead of two per run, same value
            assert set(np.concatenate(live[entity]["Scalars:scalars"])) == set(
                np.concatenate(cols["Scalars:scalars"])
            )
            continue
        for name, values in cols.items():
            got = live[entity][name]
            assert len(got) == len(values), (entity, name)
            if name == "LineStrips3D:strips":
                for a, b in zip(got, values, strict=True):
                    assert len(a) == len(b)
                    for sa, sb in zip(a, b, strict=True):
                        assert np.allclose(np.array(sa), np.array(sb)), entity
            else:
                assert np.allclose(np.array(got, dtype=float), np.array(values, dtype=float)), (
                    entity,
                    name,
                )


def test_live_view_rejects_out_of_order_steps_and_bad_modes(tmp_path):
    inputs = synthetic_inputs(total_time_s=0.2)
    rec, _ = open_live_stream(LiveMode.FILE, rrd_path=tmp_path / "x.rrd")
    view = LiveView(rec, inputs.scene, options=OPT, block_steps=5)
    view.on_step(step_data(inputs, 0))
    with pytest.raises(VizError, match="expected step 1, got 3"):
        view.on_step(step_data(inputs, 3))
    view.close()
    with pytest.raises(VizError, match="closed"):
        view.on_step(step_data(inputs, 1))
    rec.disconnect()
    with pytest.raises(VizError, match="needs rrd_path"):
        open_live_stream(LiveMode.FILE)
    with pytest.raises(VizError, match="live mode"):
        open_live_stream("spawn")
    with pytest.raises(VizError, match="block_steps"):
        LiveView(rec, inputs.scene, block_steps=0)
    with pytest.raises(VizError, match="flush_interval_s"):
        LiveView(rec, inputs.scene, flush_interval_s=0.0)


def test_live_view_flushes_on_the_wall_clock(tmp_path):
    inputs = synthetic_inputs(total_time_s=0.5)
    now = [0.0]
    rec, _ = open_live_stream(LiveMode.FILE, rrd_path=tmp_path / "c.rrd")
    view = LiveView(rec, inputs.scene, options=OPT, flush_interval_s=1.0, clock=lambda: now[0])
    for k in range(10):
        view.on_step(step_data(inputs, k))
    assert view._fill == 10  # nothing sent: no time has passed
    now[0] = 1.5
    view.on_step(step_data(inputs, 10))
    assert view._fill == 0  # a second of wall clock: the block went out
    view.close()
    rec.disconnect()
    rows, _ = read_rrd(tmp_path / "c.rrd")
    assert len(rows[ent.agent_entity(ent.TRACKING, 0)]["step"]) == 11


def test_block_min_pairwise_distance_equals_a_brute_force_loop():
    from itertools import combinations

    from gcs.viz.live import min_pairwise_distance_m

    pos = np.random.default_rng(5).standard_normal((6, 8, 3))
    want = [min(np.linalg.norm(p[a] - p[b]) for a, b in combinations(range(8), 2)) for p in pos]
    assert np.allclose(min_pairwise_distance_m(pos), want, rtol=1e-14)


def test_the_viewer_is_found_beside_python_when_the_venv_is_not_on_path(monkeypatch):
    """The README runs `.venv/bin/mqs run` without activating the venv: rerun-sdk's `rerun`
    viewer sits beside that Python, not on PATH, and `--view` crashed with rerun's
    'Failed to find Rerun Viewer executable in PATH' traceback."""
    import sys
    from pathlib import Path

    from gcs.viz import live

    beside = Path(sys.executable).with_name("rerun")
    assert beside.is_file(), "rerun-sdk installs its viewer launcher beside Python"
    monkeypatch.setenv("PATH", "/nonexistent")
    assert live.viewer_executable() == str(beside)


def test_no_viewer_anywhere_is_one_line_and_status_2(monkeypatch, capsys):
    from gcs.cli import main
    from gcs.viz import live

    monkeypatch.setattr(live, "viewer_executable", lambda: None)
    monkeypatch.setattr(live, "has_display", lambda: True)  # a desktop, but no viewer on it
    code = main(["run", "--engine", "fast", "--T", "20", "--no-log", "--view"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("mqs run: error: --view") and "--serve" in err and "--rrd" in err


def test_view_without_a_display_says_so_once_and_goes_on(monkeypatch, capsys, tmp_path):
    """#23 item 4: on a headless machine `--view` spawned a viewer that could not open a
    window, and the run failed later on a gRPC timeout (status 1, no summary)."""
    import sys

    from gcs.viz import live

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    spawned = []
    monkeypatch.setattr(live.rr, "spawn", lambda *a, **k: spawned.append(a))
    assert not live.has_display()
    assert live.has_display({"WAYLAND_DISPLAY": "wayland-0"})
    rrd = tmp_path / "run.rrd"
    rec, uri = live.open_live_stream(live.LiveMode.SPAWN, rrd_path=rrd)
    err = capsys.readouterr().err
    assert uri is None and not spawned
    assert err.count("\n") == 1 and "--serve" in err and "--rrd" in err
    rec.flush()
    assert rrd.exists()  # the file sink still records


def test_serve_prints_a_browser_address_that_serves_the_web_viewer(capsys):
    """#23 item 5: `--serve` printed only the gRPC URI; the web viewer's address (found with
    `ss`) was never printed. The printed address must answer with the viewer's page."""
    import socket
    import urllib.request
    from urllib.parse import parse_qs, urlparse

    from gcs.viz.cli import add_view_args, live_view_from_args
    from gcs.viz.live import web_viewer_url

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    p = argparse.ArgumentParser()
    add_view_args(p)
    args = p.parse_args(["--serve", "--grpc-port", str(ports[0]), "--web-port", str(ports[1])])
    sc = load_scenario(None)
    plan = plan_mission(sc, 30.0)
    traj = plan_for_time(plan.path, sc, 30.0).trajectory
    view = live_view_from_args(args, sc, plan, traj)
    try:
        err = capsys.readouterr().err
        (line,) = [ln for ln in err.splitlines() if ln.startswith("Rerun web viewer: ")]
        url, grpc = line.split()[3], line.split("gRPC ")[1].rstrip(")")
        assert urlparse(grpc).port == ports[0] and urlparse(url).port == ports[1]
        assert url == web_viewer_url(grpc, ports[1])
        assert parse_qs(urlparse(url).query)["url"] == [grpc]  # the viewer reads that stream
        with urllib.request.urlopen(url, timeout=30) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
    finally:
        view.close()


@pytest.mark.slow
def test_keep_serving_serves_the_finished_run_until_ctrl_c(tmp_path):
    """#23 item 5: the run exited as soon as it ended, leaving nothing to open."""
    import re
    import signal
    import socket
    import subprocess
    import sys
    import time
    import urllib.request
    from pathlib import Path

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    mqs = Path(sys.executable).with_name("mqs")
    cmd = [str(mqs), "run", "--engine", "fast", "--T", "10", "--no-log", "--serve",
           "--keep-serving", "--grpc-port", str(ports[0]), "--web-port", str(ports[1])]  # fmt: skip
    err_path = tmp_path / "err.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        deadline = time.monotonic() + 120
        while "still serving" not in err_path.read_text():
            assert proc.poll() is None, err_path.read_text()
            assert time.monotonic() < deadline, err_path.read_text()
            time.sleep(0.2)
        url = re.search(r"Rerun web viewer: (\S+)", err_path.read_text()).group(1)
        with urllib.request.urlopen(url, timeout=30) as page:  # still up after the run
            assert page.status == 200
        assert proc.poll() is None  # and it waits
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode in (0, 1), err_path.read_text()  # the run's verdict, not 130
    assert "flew T = 10.000 s" in out and "Traceback" not in err_path.read_text()


def test_keep_serving_is_refused_where_it_cannot_serve(capsys):
    from gcs.cli import main

    assert main(["run", "--keep-serving", "--engine", "fast"]) == 2
    assert "add --serve" in capsys.readouterr().err
    assert main(["run", "--keep-serving", "--serve"]) == 2
    assert "mqs view LOG --serve" in capsys.readouterr().err
