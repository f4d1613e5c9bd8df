"""The swarm manifest: parsed once, every bad value one line naming the key (status 2), and
what `mqs gcs|vehicle|run --manifest` refuse beside it."""

from __future__ import annotations

import pytest

from gcs.cli import main
from gcs.sitl.manifest import load_manifest, write_manifest

pytestmark = pytest.mark.timeout(120)

# TEST-NET-2, no address of this machine; nothing is ever sent there: the fusion center answers
# only vehicles it heard, and a vehicle sends its truth only once the run's first tick came
HOSTS = {"ground": "127.0.0.1", "far": "198.51.100.1"}


def _manifest(tmp_path, text: str | None = None, **settings):
    path = tmp_path / "swarm.toml"
    if text is not None:
        path.write_text(text)
        return path
    return write_manifest(
        path, HOSTS, ("ground", 24560, 24561),
        [("ground", [1, 2, 3], 25001), ("far", [4, 5, 6, 7, 8], 25004)], **settings,
    )  # fmt: skip


def test_a_manifest_places_every_agent_at_host_port(tmp_path):
    m = load_manifest(_manifest(tmp_path, loss_timeout_s=3.0))
    assert m.fusion_center.swarm_addr == ("127.0.0.1", 24560)
    assert m.fusion_center.truth_log_addr == ("127.0.0.1", 24561)
    assert m.truth_addrs()[5] == ("198.51.100.1", 25005)
    assert m.loss_timeout_s == 3.0 and m.clock == "lockstep"
    assert m.local_hosts() == {"ground"}  # 198.51.100.1 is no address of this machine
    assert not m.same_host()
    assert m.describe([8, 2, 4, 5]) == "4-5, 8 on far (198.51.100.1), 2 on ground (127.0.0.1)"


GOOD = """
[hosts]
ground = "127.0.0.1"
[fusion_center]
host = "ground"
[[vehicles]]
host = "ground"
agents = [1, 2, 3, 4, 5, 6, 7, 8]
truth_port = 25001
"""


@pytest.mark.parametrize(
    ("edit", "says"),
    [
        (("truth_port = 25001", "truth_port = 70000"), "vehicles[0].truth_port = 70000"),
        (('host = "ground"\n[[', 'host = "moon"\n[['), "fusion_center.host = 'moon'"),
        (("agents = [1, 2", "agents = [1, 1"), "places agent 1 again"),
        (("[hosts]", 'clock = "fast"\n[hosts]'), "clock = 'fast': must be one of"),
        (("[hosts]", "speedup = 2.0\n[hosts]"), 'needs clock = "realtime"'),
        (("[hosts]", "colour = 1\n[hosts]"), "unknown key 'colour'"),
        (('ground = "127.0.0.1"', 'ground = "a b"'), "hosts.ground = 'a b': must be an IPv4"),
        (("truth_port = 25001", "truth_port = 14561"), "taken by [fusion_center] truth_log_port"),
        (("agents = [1, 2, 3, 4, 5, 6, 7, 8]", "agents = [1, 2, 3, 4, 5, 6]"),
         "agents 7-8 of the scenario have no [[vehicles]] entry"),
        (("[hosts]", "[hosts"), "not valid TOML"),
    ],
)  # fmt: skip
def test_a_bad_manifest_is_one_line_naming_the_key(tmp_path, capsys, edit, says):
    path = _manifest(tmp_path, GOOD.replace(*edit))
    assert main(["gcs", "--manifest", str(path), "--no-signing", "--T", "8"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and says in err and str(path) in err, err


@pytest.mark.parametrize(
    "argv",
    [
        ["gcs", "--port", "1"],
        ["gcs", "--step-timeout", "3"],
        ["vehicle", "--sysid", "1", "--gcs", "127.0.0.1:1"],
        ["vehicle", "--sysid", "1", "--truth-ports", "1,2,3,4,5,6,7,8"],
        ["vehicle", "--sysid", "1", "--clock", "realtime"],
        ["run", "--loss-timeout", "3"],
        ["run", "--clock", "realtime"],
        ["run", "--latency-ms", "20"],
    ],
)
def test_what_the_manifest_decides_is_refused_beside_it(tmp_path, capsys, argv):
    path = _manifest(tmp_path)
    assert main([*argv, "--manifest", str(path), "--no-signing"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "manifest" in err and "drop it" in err, err


def test_a_swarm_over_hosts_needs_a_shared_key(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("MQS_SIGNING_KEY", raising=False)
    path = _manifest(tmp_path)
    assert main(["run", "--manifest", str(path), "--T", "8", "--no-log"]) == 2
    err = capsys.readouterr().err
    assert "share one signing key" in err and "--key-file" in err, err


def test_a_host_with_no_process_of_the_manifest_says_so(tmp_path, capsys):
    path = _manifest(tmp_path)
    text = path.read_text().replace('ground = "127.0.0.1"', 'ground = "198.51.100.2"')
    path.write_text(text)
    assert main(["run", "--manifest", str(path), "--no-signing"]) == 4
    err = capsys.readouterr().err
    assert "no process of" in err and "ground (198.51.100.2)" in err, err


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_run_on_the_fusion_centers_host_names_the_vehicles_that_never_connected(tmp_path, capfd):
    """Vehicles 4-8 placed on a host nobody starts: `mqs run --manifest` flies nothing, and
    says who never connected and where they were to run, status 4."""
    path = _manifest(tmp_path, connect_timeout_s=3.0)
    key = tmp_path / "key"
    from mavwire.signing import SigningKey

    SigningKey.generate().write(key)
    status = main(["run", "--manifest", str(path), "--key-file", str(key), "--T", "8",
                   "--no-log"])  # fmt: skip
    err = capfd.readouterr().err  # the fusion center's line is its own process's
    assert status == 4, err
    assert "vehicles 4-8 on far (198.51.100.1) never connected" in err, err
