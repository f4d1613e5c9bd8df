"""Every `mqs` subcommand given a missing file, a directory, a garbage file or an out-of-range
number: status 2, no traceback, and (for what the handlers check) exactly one line on stderr.

Bad values caught by argparse's `type=` checks exit 2 through `parser.error`, which `gcs.cli`'s
parser class prints as one line too.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.cli import build_parser, main

SCRIPT = Path(sys.executable).with_name("mqs")
pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def bad(tmp_path_factory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("bad")
    garbage = d / "garbage.bin"
    garbage.write_bytes(bytes(range(256)) * 3)
    text = d / "notes.txt"
    text.write_text("this is not a scenario [[[\n")
    (d / "adir").mkdir()
    return {
        "missing": str(d / "missing.toml"),
        "dir": str(d / "adir"),
        "garbage": str(garbage),
        "text": str(text),
    }


TRUTH = "1,2,3,4,5,6,7,8"
FILE_KINDS = ("missing", "dir", "garbage", "text")


def _handler_cases(bad: dict[str, str]) -> dict[str, list[list[str]]]:
    """Per subcommand, argument lists its handler refuses (after argparse accepted them)."""
    scen = [["--scenario", bad[k]] for k in FILE_KINDS]
    keys = [["--key-file", bad[k]] for k in ("missing", "dir", "garbage")]
    veh = ["vehicle", "--sysid", "1", "--truth-ports", TRUTH]
    return {
        "view": [["view", bad[k]] for k in FILE_KINDS]
        + [["view", bad["garbage"], "--rrd", "x.txt"]],
        "plan": [["plan", *a] for a in scen] + [["plan", "--T", "0.005"]],  # under one step
        "run": [["run", *a] for a in scen]
        + [["run", "--T", "50", *a] for a in keys]
        + [["run", "--T", "0.001"], ["run", "--engine", "fast", "--T", "0.009"]],
        "report": [["report", *a] for a in scen]
        + [["report", "--T", "50", "--out", bad["garbage"]], ["report", "--rrd", "x.txt"]],
        "scenario": [["scenario", "check", bad[k]] for k in FILE_KINDS],
        "vehicle": [[*veh, "--no-signing", *a] for a in scen]
        + [[*veh, *a] for a in keys]
        + [
            ["vehicle", "--sysid", "0", "--truth-ports", TRUTH, "--no-signing"],
            ["vehicle", "--sysid", "99", "--truth-ports", TRUTH, "--no-signing"],
            ["vehicle", "--sysid", "1", "--truth-ports", "1,2", "--no-signing"],
            [*veh, "--no-signing", "--setpoint-timeout", "-1"],
            [*veh, "--no-signing", "--setpoint-timeout", "nan"],
        ],
        "gcs": [["gcs", "--no-signing", *a] for a in scen]
        # --T: without it the T* search (~20 s) runs before the key is read (reported)
        + [["gcs", "--T", "50", *a] for a in keys]
        + [
            ["gcs", "--no-signing", "--T", "0.001"],
            ["gcs", "--no-signing", "--T", "50", "--port", "70000"],
            ["gcs", "--no-signing", "--T", "50", "--truth-log-port", "-5"],
        ],
        "replay": [["replay", bad[k]] for k in FILE_KINDS],
        "inspect": [["inspect", bad[k]] for k in FILE_KINDS],
        "log": [["log", "recover", bad[k], bad["missing"] + ".out"] for k in FILE_KINDS],
        "sweep": [["sweep", bad[k]] for k in FILE_KINDS]
        + [["sweep", bad["text"], "--out", bad["dir"]]],
    }


# Values argparse's type= checks refuse (exit 2 via parser.error).
ARGPARSE_CASES = {
    "view": [
        ["view"],
        ["view", "x.mcap", "--grpc-port", "70000"],
        ["view", "x.mcap", "--spawn", "--serve"],
    ],
    "plan": [
        ["plan", "--T", "-5"],
        ["plan", "--T", "nan"],
        ["plan", "--T", "0"],
        ["plan", "--T", "1e308"],
    ],  # fmt: skip
    "run": [
        ["run", "--T", "inf"],
        ["run", "--engine", "fast", "--T", "1e308"],  # an OverflowError once (#23 item 12)
        ["run", "--engine", "fast", "--T", "1e300"],  # a ValueError
        ["run", "--engine", "fast", "--T", "1e12"],  # a 728 TiB allocation
        ["run", "--engine", "warp"],
        ["run", "--engine", "fast", "--grpc-port", "70000"],
        ["run", "--T", "50", "--no-signing", "--key-file", "k.key"],
    ],
    "report": [["report", "--T", "-1e9"], ["report", "--T", "abc"], ["report", "--T", "1e9"]],
    "scenario": [["scenario", "show", "extra"], ["scenario", "check"]],
    "vehicle": [
        ["vehicle", "--sysid", "x", "--truth-ports", TRUTH],
        ["vehicle", "--sysid", "1", "--truth-ports", "0,1"],
        ["vehicle", "--sysid", "1", "--truth-ports", TRUTH, "--gcs", "host:99999"],
        ["vehicle", "--sysid", "1", "--truth-ports", TRUTH, "--start", "1,2,nan"],
        ["vehicle", "--sysid", "1", "--truth-ports", TRUTH, "--no-signing", "--key-file", "k"],
    ],
    "gcs": [
        ["gcs", "--port", "many"],
        ["gcs", "--T", "soon"],
        ["gcs", "--T", "1e12"],
        ["gcs", "--no-signing", "--T", "-1"],
        ["gcs", "--no-signing", "--key-file", "k.key"],  # the key file was silently ignored
    ],
    "replay": [["replay", "x.mcap", "--speed", "-2"]],
    "inspect": [["inspect"]],
    "log": [["log", "recover", "only-one"]],
    "sweep": [
        ["sweep"],
        ["sweep", "s.toml", "--workers", "0"],
        ["sweep", "s.toml", "--workers", "2", "--scheduler", "tcp://x:1"],
    ],  # fmt: skip
}


def _subcommands() -> set[str]:
    parser = build_parser()
    subs = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    return set(subs[0].choices)


def _check_one_line(code: int, err: str, argv: list[str]) -> None:
    assert code == 2, (argv, code, err)
    assert "Traceback" not in err, (argv, err)
    assert err.count("\n") == 1 and err.endswith("\n"), (argv, err)
    assert err.startswith(f"mqs {argv[0]}: error: "), (argv, err)


def test_every_subcommand_has_bad_input_cases(bad):
    cases = _handler_cases(bad)
    missing = _subcommands() - set(cases)
    assert not missing, f"add bad-input cases for {sorted(missing)}"
    assert not _subcommands() - set(ARGPARSE_CASES)


def test_handlers_answer_bad_files_and_values_with_one_line(bad, capsys):
    commands = _subcommands()
    n = 0
    for name, cases in _handler_cases(bad).items():
        if name not in commands:
            continue
        for argv in cases:
            code = main(argv)
            _check_one_line(code, capsys.readouterr().err, argv)
            n += 1
    assert n >= 40


def test_file_errors_name_the_file(bad, capsys):
    for kind in FILE_KINDS:
        assert main(["plan", "--scenario", bad[kind]]) == 2
        assert bad[kind] in capsys.readouterr().err


def test_argparse_refusals_exit_2_and_name_the_argument(capsys):
    commands = _subcommands()
    for name, cases in ARGPARSE_CASES.items():
        if name not in commands:
            continue
        for argv in cases:
            with pytest.raises(SystemExit) as exc:
                main(argv)
            err = capsys.readouterr().err
            assert exc.value.code == 2, argv
            assert "Traceback" not in err
            last = err.strip().splitlines()[-1]
            assert last.startswith("mqs") and ": error: " in last, (argv, err)


@pytest.mark.xfail(
    type(build_parser()).error is argparse.ArgumentParser.error,
    strict=True,
    reason="argparse's own error() prints its usage block before the error line; gcs.cli "
    "needs a parser class whose error() prints one line (subparsers inherit it)",
)
def test_argparse_refusals_are_one_line(capsys):
    commands = _subcommands()
    for name, cases in ARGPARSE_CASES.items():
        if name not in commands:
            continue
        for argv in cases:
            with pytest.raises(SystemExit) as exc:
                main(argv)
            err = capsys.readouterr().err
            assert exc.value.code == 2 and "Traceback" not in err, (argv, err)
            assert err.count("\n") == 1 and err.startswith("mqs") and ": error: " in err, (
                argv,
                err,
            )


@pytest.mark.parametrize(
    "argv",
    [
        ["plan", "--scenario", "MISSING"],
        ["scenario", "check", "DIR"],
        ["vehicle", "--sysid", "42", "--truth-ports", TRUTH, "--no-signing"],
    ],
)
def test_console_script_gives_one_line_and_status_2(bad, argv):
    argv = [bad["missing"] if a == "MISSING" else bad["dir"] if a == "DIR" else a for a in argv]
    out = subprocess.run([str(SCRIPT), *argv], capture_output=True, text=True, timeout=60)
    _check_one_line(out.returncode, out.stderr, argv)
    assert out.stdout == ""


def test_sitl_run_that_cannot_start_leaves_no_empty_log(tmp_path, monkeypatch, capsys):
    """The log name is reserved (an empty file) before the launch; a launch that fails takes
    the reservation back instead of leaving an empty .mcap in the log folder."""
    from gcs.sitl import launcher

    def fail(*_a, **_k):
        raise launcher.LaunchError("vehicle 3 did not start")

    monkeypatch.setattr(launcher, "launch_sitl", fail)
    out = tmp_path / "logs"
    assert main(["run", "--T", "50", "--no-signing", "--json", "--out", str(out)]) == 4
    assert "vehicle 3 did not start" in capsys.readouterr().err
    assert out.is_dir() and list(out.iterdir()) == []


def test_out_that_is_a_file_is_one_line_and_kept(tmp_path, capsys):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("keep me")
    argv = ["run", "--engine", "fast", "--T", "50", "--out", str(a_file)]
    code = main(argv)
    _check_one_line(code, capsys.readouterr().err, argv)
    assert a_file.read_text() == "keep me"


@pytest.mark.parametrize("engine", ["sitl", "fast"])
def test_run_json_without_a_feasible_time_prints_json(tmp_path, capsys, engine):
    """No feasible T in the bracket: exit 1 and, with --json, the plan as JSON on stdout (the
    SITL engine printed the text plan instead)."""
    from gcs.scenario import default_scenario_text

    path = tmp_path / "short.toml"
    path.write_text(default_scenario_text().replace("t_max_s = 2000.0", "t_max_s = 30.0"))
    argv = ["run", "--engine", engine, "--json", "--no-log", "--scenario", str(path)]
    assert main(argv) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["plan"]["total_time_s"] is None and out["run"] is None
    assert out["plan"]["tstar"]["t_star_s"] is None


def test_a_reader_that_goes_away_is_not_a_traceback():
    """`mqs scenario show | head -1`: the reader closes the pipe before mqs writes; mqs ends
    quietly with 141 (128 + SIGPIPE, what a shell reports) instead of a BrokenPipeError
    traceback."""
    proc = subprocess.Popen(
        [str(SCRIPT), "scenario", "generate", "--agents", "64"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # before the interpreter has even started
    try:
        err = proc.stderr.read().decode()
        code = proc.wait(timeout=60)
    finally:
        proc.kill()
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert code == 141 and err == "", (code, err)


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--engine", "fast", "--no-log"],
        ["run", "--engine", "fast"],
        ["run", "--no-signing"],
        ["report"],
    ],
)
def test_rrd_in_a_missing_folder_is_refused_before_flying(tmp_path, monkeypatch, capsys, argv):
    """`--rrd` into a folder that does not exist: one line and status 2 before anything flies
    (it was refused only after the whole run, whose result was then lost)."""
    from gcs import engine
    from gcs.sitl import launcher

    def flew(*_a, **_k):
        raise AssertionError("flew before checking --rrd")

    monkeypatch.setattr(engine, "run_mission", flew)
    monkeypatch.setattr(launcher, "launch_sitl", flew)
    rrd = str(tmp_path / "no" / "such" / "x.rrd")
    full = [*argv, "--T", "20", "--rrd", rrd]
    if "--out" not in full and argv[0] == "run":
        full += ["--out", str(tmp_path / "logs")]
    code = main(full)
    err = capsys.readouterr().err
    _check_one_line(code, err, full)
    assert str(tmp_path / "no" / "such") in err
    assert not (tmp_path / "logs").exists() or list((tmp_path / "logs").iterdir()) == []


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--speedup", "5"],  # lockstep has no speed-up: it was silently ignored
        ["run", "--engine", "fast", "--speedup", "5"],
        ["run", "--engine", "fast", "--clock", "realtime"],
        ["run", "--engine", "fast", "--key-file", "k.key"],
        ["gcs", "--speedup", "5"],
        ["vehicle", "--sysid", "1", "--truth-ports", TRUTH, "--speedup", "5"],
    ],
)
def test_options_the_chosen_clock_or_engine_ignores_are_refused(monkeypatch, capsys, argv):
    from gcs import engine
    from gcs.sitl import launcher

    def flew(*_a, **_k):
        raise AssertionError("flew with an option it ignores")

    monkeypatch.setattr(engine, "run_mission", flew)
    monkeypatch.setattr(launcher, "launch_sitl", flew)
    full = [*argv] + ([] if "--key-file" in argv else ["--no-signing"])
    full += ["--T", "20", "--no-log"] if argv[0] == "run" else []
    code = main(full)
    err = capsys.readouterr().err
    _check_one_line(code, err, full)
    assert ("--speedup" in err) if "--speedup" in argv else True, err


def test_fusion_center_whose_port_is_taken_ends_and_closes_its_log(tmp_path):
    """`mqs gcs --log` on a port another socket holds: one line, status 2, at once, and the
    log it had opened closed (its writer used to keep the process alive for good)."""
    import socket

    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    try:
        port = str(holder.getsockname()[1])
        argv = ["gcs", "--no-signing", "--T", "8", "--port", port, "--log",
                str(tmp_path / "fc.mcap"), "--quiet"]  # fmt: skip
        out = subprocess.run([str(SCRIPT), *argv], capture_output=True, text=True, timeout=60)
    finally:
        holder.close()
    _check_one_line(out.returncode, out.stderr, argv)
    assert "cannot bind" in out.stderr and port in out.stderr


def test_free_udp_ports_are_below_the_ephemeral_range() -> None:
    """Ports the launcher hands its children are never ones the OS gives a bind to port 0
    (a vehicle's own socket) meanwhile."""
    from gcs.sitl.launcher import _ephemeral_low, free_udp_ports

    low = _ephemeral_low()
    if low is None:
        pytest.skip("no ephemeral range to read on this system")
    ports = free_udp_ports(40)
    assert len(set(ports)) == 40 and all(20000 <= p < low for p in ports)


@pytest.mark.parametrize(
    "argv, prog",
    [(["run", "--TT", "60"], "mqs run"), (["inspect", "x.mcap", "-z"], "mqs inspect"),
     (["--bogus"], "mqs")],
)  # fmt: skip
def test_unrecognized_arguments_are_named_by_their_command(capsys, argv, prog):
    """#23 item 14: `mqs run --TT 60` was refused as `mqs: error: …`."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"{prog}: error: unrecognized arguments: ")
    assert f"(see {prog} --help)" in err


def test_a_command_group_without_its_action_is_a_usage_error(capsys):
    """`mqs scenario` exited 0 where `mqs log` exits 2: both are usage errors now."""
    for group in ("scenario", "log"):
        with pytest.raises(SystemExit) as exc:
            main([group])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith(f"mqs {group}: error: ") and err.count("\n") == 1


def test_fast_engine_refusals_say_only_what_applies(capsys):
    """The loss-table hint belongs to --link-faults alone; --no-signing has no meaning
    without a wire."""
    assert main(["run", "--engine", "fast", "--clock", "realtime", "--no-log"]) == 2
    assert "loss_table" not in capsys.readouterr().err
    assert main(["run", "--engine", "fast", "--no-signing", "--no-log"]) == 2
    assert "--no-signing: for the SITL engine" in capsys.readouterr().err
    assert main(["run", "--engine", "fast", "--link-faults", "loss=0.1", "--no-log"]) == 2
    assert "bench/loss_table.py" in capsys.readouterr().err


@pytest.mark.parametrize("engine", ["sitl", "fast"])
def test_out_that_is_a_file_is_refused_before_planning(tmp_path, monkeypatch, capsys, engine):
    """#23 item 14: `--out README.md` failed only after the T* search."""
    from gcs import mission

    def planned(*_a, **_k):
        raise AssertionError("planned before checking --out")

    monkeypatch.setattr(mission, "plan_mission", planned)
    a_file = tmp_path / "README.md"
    a_file.write_text("keep me")
    argv = ["run", "--engine", engine, "--out", str(a_file)]
    code = main(argv)
    err = capsys.readouterr().err
    _check_one_line(code, err, argv)
    assert "is a file, not a folder" in err and a_file.read_text() == "keep me"


@pytest.mark.parametrize("argv", [["run"], ["gcs", "--no-signing"]])
def test_a_swarm_beyond_the_sitl_system_ids_is_refused_before_planning(
    tmp_path, monkeypatch, capsys, argv
):
    """Agents are sysids 1..N and the fusion center is 250: 250 agents collide with it (the
    SITL said so only after planning, and for 250..255 not at all)."""
    from gcs import mission
    from gcs.scenario_generate import generate_scenario_text

    monkeypatch.setattr(mission, "plan_mission", lambda *a, **k: pytest.fail("planned"))
    path = tmp_path / "s250.toml"
    path.write_text(generate_scenario_text(250, 3.0))
    full = [*argv, "--scenario", str(path)]
    code = main(full)
    err = capsys.readouterr().err
    _check_one_line(code, err, full)
    assert "has 250 agents" in err and "at most 249" in err and "--engine fast" in err
