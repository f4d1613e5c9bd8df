"""Campaigns (`mqs sweep`): every task once, resumable, the same rows on local processes and
on a Dask cluster, and a killed worker costs only its tasks' time, never a row."""

from __future__ import annotations

import csv
import os
import signal
import threading
import time

import pytest
from engine_scenarios import edited_default

from gcs.cli import main
from gcs.engine import run_mission
from gcs.planning.plan import make_plan
from gcs.sweep.runner import run_campaign
from gcs.sweep.spec import SpecError, load_spec
from gcs.sweep.tasks import task_scenario


def _spec(tmp_path, seeds: int = 2, grid: str = "total_time_s = [3.0, 4.0]") -> str:
    (tmp_path / "short.toml").write_text(edited_default())
    path = tmp_path / "spec.toml"
    path.write_text(f'scenario = "short.toml"\nseeds = {seeds}\n[grid]\n{grid}\n')
    return str(path)


def _rows(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _same(a: list[dict], b: list[dict]) -> bool:
    """The same rows, whatever order they finished in, apart from their wall time."""

    def strip(rows):
        return sorted(({k: v for k, v in r.items() if k != "wall_s"} for r in rows),
                      key=lambda r: r["task"])  # fmt: skip

    return strip(a) == strip(b)


def test_a_campaign_runs_every_task_once_and_resumes(tmp_path) -> None:
    campaign = load_spec(_spec(tmp_path))
    out = tmp_path / "out.csv"
    rep = run_campaign(campaign, out, workers=2)
    rows = _rows(out)
    assert (rep.total, rep.ran, rep.skipped) == (4, 4, 0)
    assert sorted(r["task"] for r in rows) == sorted(t.key for t in campaign.tasks())
    # a row is what the engine gives for that task's scenario
    task = campaign.tasks()[3]
    sc = task_scenario(campaign, task)
    want = run_mission(sc, make_plan(sc, 4.0).trajectory, record=False)
    row = next(r for r in rows if r["task"] == task.key)
    assert float(row["max_tracking_error_m"]) == max(want.safety["max_tracking_error_m"])
    assert row["feasible"] == str(want.feasible)
    again = run_campaign(campaign, out, workers=2)  # resumed: nothing left to do
    assert (again.ran, again.skipped) == (0, 4) and _rows(out) == rows


def test_the_command_resumes_and_draws_its_figures(tmp_path, capsys) -> None:
    import matplotlib.image

    spec = _spec(tmp_path, grid='total_time_s = [3.0, 4.0]\n"latency.one_way_ms" = [0.0, 20.0]')
    out = tmp_path / "c.csv"
    assert main(["sweep", spec, "--out", str(out), "--workers", "2"]) == 0
    said = capsys.readouterr().out
    assert "8 tasks run (0 done before" in said
    names = {"success_vs_t.png", "errors_vs_total_time_s.png", "errors_vs_latency_one_way_ms.png"}
    figs = tmp_path / "c-figures"
    assert {p.name for p in figs.iterdir()} == names
    for p in figs.iterdir():
        assert matplotlib.image.imread(p).shape[0] > 100  # a real picture
    assert main(["sweep", spec, "--out", str(out), "--no-figures", "--json"]) == 0
    assert '"ran": 0' in capsys.readouterr().out


def _kill_a_worker_once_rows_appear(out, parent: int, sig=signal.SIGKILL) -> threading.Thread:
    """SIGKILL one worker process of ``parent`` once the first row is written."""

    def kill() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if out.exists() and len(out.read_text().splitlines()) >= 2:
                kids = _children(parent)
                if kids:
                    os.kill(kids[-1], sig)
                    return
            time.sleep(0.02)

    t = threading.Thread(target=kill, daemon=True)
    t.start()
    return t


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
                with open(f"/proc/{entry}/cmdline", "rb") as fh:
                    cmd = fh.read()
            except OSError:
                continue
            # multiprocessing's spawned workers, not its resource tracker
            if int(fields[1]) == pid and fields[0] != "Z" and b"spawn_main" in cmd:
                kids.append(int(entry))
    return sorted(kids)


@pytest.mark.timeout(300)
def test_a_killed_local_worker_loses_no_task_and_doubles_none(tmp_path) -> None:
    campaign = load_spec(_spec(tmp_path, seeds=4))
    out = tmp_path / "out.csv"
    killer = _kill_a_worker_once_rows_appear(out, os.getpid())
    rep = run_campaign(campaign, out, workers=2)
    killer.join(5)
    rows = _rows(out)
    assert rep.restarts >= 1  # the pool broke and was rebuilt
    keys = [r["task"] for r in rows]
    assert sorted(keys) == sorted(t.key for t in campaign.tasks())  # each exactly once
    clean = tmp_path / "clean.csv"
    run_campaign(campaign, clean, workers=2)
    assert _same(rows, _rows(clean))


@pytest.fixture(scope="module")
def cluster():
    import distributed

    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as c:
        yield c


@pytest.mark.requires("distributed")
@pytest.mark.timeout(300)
def test_a_dask_cluster_gives_the_rows_local_processes_give(tmp_path, cluster) -> None:
    campaign = load_spec(_spec(tmp_path))
    local, dask = tmp_path / "local.csv", tmp_path / "dask.csv"
    run_campaign(campaign, local, workers=2)
    rep = run_campaign(campaign, dask, scheduler=cluster.scheduler_address)
    assert rep.ran == 4
    assert _same(_rows(local), _rows(dask))


@pytest.mark.requires("distributed")
@pytest.mark.timeout(300)
def test_a_killed_dask_worker_loses_no_task_and_doubles_none(tmp_path, cluster) -> None:
    campaign = load_spec(_spec(tmp_path, seeds=4))
    out = tmp_path / "out.csv"
    # kill one worker process (its nanny starts another)
    from distributed import Client

    with Client(cluster) as client:
        workers = sorted(client.run(os.getpid).values())
    assert len(workers) == 2

    killed: list[int] = []

    def kill() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if out.exists() and len(out.read_text().splitlines()) >= 2:
                os.kill(workers[0], signal.SIGKILL)
                killed.append(workers[0])
                return
            time.sleep(0.02)

    t = threading.Thread(target=kill, daemon=True)
    t.start()
    rep = run_campaign(campaign, out, scheduler=cluster.scheduler_address)
    t.join(5)
    keys = [r["task"] for r in _rows(out)]
    assert killed  # a worker died mid-campaign
    assert rep.ran == len(keys) == 8
    assert sorted(keys) == sorted(t.key for t in campaign.tasks())


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("seeds = 0\n", "seeds = 0"),
        ("[grid]\nspeed = [1.0]\n", "grid.speed cannot be swept"),
        ("[grid]\ntotal_time_s = []\n", "must be a non-empty list"),
        ("[grid]\ntotal_time_s = [-1.0]\n", "grid.total_time_s value -1.0"),
        ("[grid]\nagents = [3]\n", "grid.agents value 3"),
        ('[grid]\n"latency.one_way_ms" = [5000.0]\n', "latency.one_way_ms value 5000.0"),
        ("workers = 2\n", "unknown key 'workers'"),
        ('scenario = "missing.toml"\n', "missing.toml"),
    ],
)
def test_a_bad_spec_is_named_in_one_line(tmp_path, body, message, capsys) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(SpecError if "missing" not in message else Exception, match=message):
        load_spec(path)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o.csv")]) == 2
    assert message in capsys.readouterr().err


def test_results_of_another_campaign_are_not_mixed_in(tmp_path, capsys) -> None:
    out = tmp_path / "out.csv"
    out.write_text("task,other\nx,1\n")
    spec = _spec(tmp_path)
    assert main(["sweep", spec, "--out", str(out), "--no-figures"]) == 2
    assert "another campaign's results" in capsys.readouterr().err
    assert out.read_text() == "task,other\nx,1\n"  # nothing written over
    # the same columns, but the scenario changed under the same SPEC: not resumed either
    good = tmp_path / "good.csv"
    assert main(["sweep", spec, "--out", str(good), "--no-figures", "--workers", "1"]) == 0
    (tmp_path / "short.toml").write_text(edited_default(extra={"seed": "7"}))
    assert main(["sweep", spec, "--out", str(good), "--no-figures"]) == 2
    assert "another campaign's results" in capsys.readouterr().err


def test_a_row_cut_short_by_a_kill_is_run_again(tmp_path) -> None:
    campaign = load_spec(_spec(tmp_path))
    out = tmp_path / "out.csv"
    run_campaign(campaign, out, workers=1)
    text = out.read_text()
    out.write_text(text[: text.rindex("\n", 0, -1) + 1] + text.splitlines()[-1][:20])
    rep = run_campaign(campaign, out, workers=1)
    assert rep.ran == 1  # the last row, cut short, is run again; the rest stand
    assert sorted(r["task"] for r in _rows(out)) == sorted(t.key for t in campaign.tasks())


def test_a_scenario_with_its_own_t_is_flown_not_searched(tmp_path) -> None:
    text = edited_default().replace("dt_s = 0.01", "dt_s = 0.01\ntotal_time_s = 3.0", 1)
    (tmp_path / "short.toml").write_text(text)
    spec = tmp_path / "spec.toml"
    spec.write_text('scenario = "short.toml"\nseeds = 1\n[grid]\n"safety.delta_m" = [0.5]\n')
    rep = run_campaign(load_spec(spec), tmp_path / "o.csv", workers=1)
    (row,) = _rows(tmp_path / "o.csv")
    assert rep.ran == 1 and row["tstar_searched"] == "False"
    assert row["total_time_flown_s"] == "3.0"
