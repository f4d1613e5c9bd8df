"""The SITL fusion center evaluates, logs and streams every step while it flies.

A live Rerun recording made by the fusion-center process holds every step's entities, with the
truth that came on the evaluation port; the run log holds truth and safety metrics per step, so
a fusion center killed mid-run leaves them up to the crash.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest
from engine_scenarios import short_scenario
from test_sitl import _children_of, _LaunchedPids
from test_viz_recording import read_rrd

from gcs.logbook import topics
from gcs.logbook.encoding import decode_array
from gcs.logbook.reader import open_log
from gcs.sitl.launcher import LaunchError, launch_sitl
from gcs.viz import entities as ent

T_S = 4.0


@pytest.fixture(scope="module")
def scenario():
    return short_scenario()


def _records(log, topic):
    return [json.loads(d) for _t, _lt, _pt, d in log.raw_messages([topic])]


@pytest.mark.slow
@pytest.mark.timeout(600)
# a recording without its footer was not finished (the fusion center skipped its exit)
@pytest.mark.filterwarnings("error::rerun.error_utils.RerunWarning")
def test_a_live_recording_of_a_sitl_run_holds_every_step(scenario, tmp_path):
    rrd, log_path = tmp_path / "live.rrd", tmp_path / "run.mcap"
    out = launch_sitl(
        scenario, T_S, key=None, timeout_s=300, log_path=log_path, fc_args=["--rrd", str(rrd)]
    )
    k, n = out.estimates.shape[0], scenario.n_agents
    rows, static = read_rrd(rrd)
    for entity in ent.per_agent_plot_entities(n):
        assert rows[entity]["step"] == list(range(k)), entity
    for entity in (ent.MIN_SEPARATION, ent.CERTIFICATE_VALUE):
        assert rows[entity]["step"] == list(range(k))
    for entity in (ent.AGENTS_TRUE, ent.AGENTS_ESTIMATE, ent.AGENTS_COVARIANCE, ent.TRAILS):
        assert rows[entity]["step"], entity
    assert {ent.WAYPOINTS, ent.LEADER_PATHS} <= static
    # the plotted errors are the run's: truth from the evaluation port, the filter's estimate
    pos_true = out.truth[:, :, 0, :]
    est_err = np.linalg.norm(out.estimates[:, :, 0, :].transpose(0, 2, 1) - pos_true, axis=2)
    for i in range(n):
        got = np.concatenate(rows[ent.agent_entity(ent.ESTIMATION, i)]["Scalars:scalars"])
        assert np.allclose(got, est_err[:, i], rtol=1e-6, atol=1e-9)
    # the log: truth and safety metrics of every step, in step order
    with open_log(log_path) as log:
        truth = _records(log, topics.TRUTH_SWARM)
        safety = _records(log, topics.SAFETY_STEP)
    assert [r["step"] for r in truth] == list(range(k))
    assert [r["step"] for r in safety] == list(range(k))
    derivs = np.stack([decode_array(r["derivs"]) for r in truth])
    assert np.array_equal(derivs, out.truth)
    track = np.stack([decode_array(r["tracking_error_m"]) for r in safety])
    logged_max = np.asarray(out.summary["run"]["safety"]["max_tracking_error_m"])
    assert np.allclose(track.max(axis=0), logged_max, rtol=1e-12)
    sep = min(float(decode_array(r["min_separation_m"])[0]) for r in safety)
    assert sep == pytest.approx(out.summary["run"]["safety"]["min_separation_m"], rel=1e-12)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_killed_fusion_center_leaves_truth_and_safety_up_to_the_crash(scenario, tmp_path):
    log_path = tmp_path / "crash.mcap"
    before = set(_children_of(os.getpid()))
    launched = _LaunchedPids()

    def kill_the_fusion_center() -> None:
        # the fusion center is the first pid the launcher names; kill it once its log holds
        # some steps
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            if len(launched.pids) == scenario.n_agents + 1 and log_path.exists():
                if log_path.stat().st_size > 1_000_000:
                    os.kill(launched.pids[0], signal.SIGKILL)
                    return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_the_fusion_center, daemon=True)
    killer.start()
    with pytest.raises(LaunchError, match="fusion center exited"):
        launch_sitl(scenario, 60.0, key=None, timeout_s=300, log_path=log_path, progress=launched)
    killer.join(timeout=5)
    # the log's writer outlives the fusion center and closes the log validly, marked aborted
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            log = open_log(log_path)
            break
        except Exception:
            time.sleep(0.2)
    with log:
        est = _records(log, topics.ESTIMATE)
        truth = _records(log, topics.TRUTH_SWARM)
        safety = _records(log, topics.SAFETY_STEP)
        assert log.metadata()["mqs.end"]["status"] == "aborted"
    assert 20 < len(est) < 6000
    # truth lags the estimate by the evaluation port's two steps (three when the log ends
    # between a step's estimate and the truth it lets out), nothing more
    assert len(truth) >= len(est) - 3
    assert [r["step"] for r in truth] == list(range(len(truth)))
    assert len(safety) == len(truth)
    time.sleep(0.2)
    assert set(_children_of(os.getpid())) <= before  # the vehicles went with it


@pytest.mark.parametrize(
    ("argv", "passed"),
    [
        (["--serve"], ["--serve", "--grpc-port", "9876"]),
        (["--view", "--rrd", "a.rrd"], ["--view", "--grpc-port", "9876", "--rrd", "a.rrd"]),
        (
            ["--serve", "--grpc-port", "9000", "--web-port", "9001"],
            ["--serve", "--grpc-port", "9000", "--web-port", "9001"],
        ),
    ],
)
def test_mqs_run_passes_its_live_view_options_to_the_fusion_center(argv, passed):
    from gcs.cli import build_parser
    from gcs.cli_mission import _live_view_args

    parser = build_parser()
    assert _live_view_args(parser.parse_args(["run", *argv])) == passed
    gcs_args = parser.parse_args(["gcs", *passed])  # the fusion center takes them as they are
    assert (gcs_args.view, gcs_args.serve) == ("--view" in argv, "--serve" in argv)
    assert gcs_args.rrd == ("a.rrd" if "--rrd" in argv else None)
