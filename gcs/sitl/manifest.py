"""The swarm manifest: which SITL process runs on which host, and at which addresses.

A TOML file (docs/manifest.md) read by `mqs gcs --manifest M`, `mqs vehicle --manifest M
--sysid N` and `mqs run --manifest M`, so that every process of a swarm spread over several
hosts takes its addresses, clock and timeouts from one place and they all agree. Parsed once
into frozen dataclasses here; a bad value is one line naming the file, the key and what would
be valid (status 2), an unknown key is refused by name.
"""

from __future__ import annotations

import ipaddress
import socket
import tomllib
from dataclasses import dataclass
from pathlib import Path

from gcs.errors import ScenarioError
from gcs.scenario import Scenario, TomlTable
from mavwire.endpoint import Address

CLOCKS = ("lockstep", "realtime")
MAX_MANIFEST_BYTES = 1 << 20
# defaults, the same as a run on one host (`mqs run`, `mqs gcs`, `mqs vehicle`)
LOSS_TIMEOUT_S = 5.0  # gcs.cli_mission.LOSS_TIMEOUT_S
CONNECT_TIMEOUT_S = 60.0  # FusionCenterProcess's connect_timeout_s
RETRANSMIT_S = 1.0  # gcs.sitl.fusion_process.RETRANSMIT_CLEAN_S
EXIT_AFTER_S = 180.0  # gcs.sitl.cli.EXIT_AFTER_S


class ManifestError(ScenarioError):
    """A manifest file is missing, malformed, or does not fit its scenario (status 2)."""


@dataclass(frozen=True)
class FusionCenterPlace:
    """Where the fusion center runs: ``address`` is what vehicles send to, ``bind`` what it
    binds (the same unless the manifest says, e.g. 0.0.0.0)."""

    host: str
    address: str
    bind: str
    port: int  # the swarm port
    truth_log_port: int  # the evaluation port

    @property
    def swarm_addr(self) -> Address:
        return (self.address, self.port)

    @property
    def truth_log_addr(self) -> Address:
        return (self.address, self.truth_log_port)


@dataclass(frozen=True)
class VehiclePlace:
    """Where vehicle ``agent_id`` runs; its truth-channel port is ``address:truth_port``."""

    agent_id: int
    host: str
    address: str
    bind: str
    truth_port: int

    @property
    def truth_addr(self) -> Address:
        return (self.address, self.truth_port)


@dataclass(frozen=True)
class Manifest:
    """A parsed manifest; see docs/manifest.md for its keys."""

    path: Path
    scenario: Path | None  # None: --scenario, or the embedded default
    clock: str
    speedup: float
    loss_timeout_s: float
    connect_timeout_s: float
    retransmit_s: float
    exit_after_s: float
    hosts: dict[str, str]  # name -> address
    fusion_center: FusionCenterPlace
    vehicles: dict[int, VehiclePlace]  # agent id -> place, every agent once

    def truth_addrs(self) -> dict[int, Address]:
        """Every vehicle's truth-channel address, by agent id."""
        return {i: v.truth_addr for i, v in self.vehicles.items()}

    def check_scenario(self, sc: Scenario) -> None:
        """Every agent of ``sc`` placed once, and no agent it lacks."""
        want, have = set(sc.agent_ids), set(self.vehicles)
        if want != have:
            missing, extra = sorted(want - have), sorted(have - want)
            what = (f"agents {_ranges(missing)} of the scenario have no [[vehicles]] entry"
                    if missing else f"[[vehicles]] places agents {_ranges(extra)}, which "
                    f"{sc.source} does not have (it has {_ranges(sorted(want))})")  # fmt: skip
            raise ManifestError(f"{self.path}: {what}")

    def local_hosts(self) -> set[str]:
        """The names of the hosts this machine is: those whose bind address it can bind
        (every 127.x address is local; an address of another host is not)."""
        return {name for name, addr in self.hosts.items() if _can_bind(addr)}

    def same_host(self) -> bool:
        """Whether every process of the swarm is on one host (the truth board can serve)."""
        names = {self.fusion_center.host} | {v.host for v in self.vehicles.values()}
        return len(names) == 1

    def describe(self, agent_ids: list[int]) -> str:
        """Agents grouped by host: "4-8 on hostB (10.0.0.3), 2 on hostA (10.0.0.2)"."""
        by_host: dict[str, list[int]] = {}
        for i in sorted(agent_ids):
            by_host.setdefault(self.vehicles[i].host, []).append(i)
        return ", ".join(
            f"{_ranges(ids)} on {h} ({self.hosts[h]})" for h, ids in sorted(by_host.items())
        )


def _ranges(ids: list[int]) -> str:
    """[1, 2, 3, 5] -> "1-3, 5"."""
    runs: list[list[int]] = []
    for i in ids:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def _can_bind(address: str) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((address, 0))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _address(t: TomlTable, name: str, default: object = ...) -> str:
    value = t.string(name) if default is ... else t.string(name, default)
    try:
        ipaddress.IPv4Address(value)
        return value
    except ValueError:
        pass
    labels = value.split(".")
    if (
        not value
        or len(value) > 253
        or not all(lab and len(lab) <= 63 and lab.replace("-", "").isalnum() for lab in labels)
    ):
        raise t.error(name, value, "must be an IPv4 address (10.0.0.2) or a host name")
    return value


def _port(t: TomlTable, name: str, default: object = ...) -> int:
    value = t.integer(name) if default is ... else t.integer(name, default)
    if not 1 <= value <= 65535:
        raise t.error(name, value, "must be a UDP port in 1..65535")
    return value


def load_manifest(path: str | Path) -> Manifest:
    """Read and validate a manifest file (ManifestError, one line, on anything wrong)."""
    p = Path(path)
    try:
        if p.is_file() and p.stat().st_size > MAX_MANIFEST_BYTES:
            raise ManifestError(f"{p}: a manifest is at most {MAX_MANIFEST_BYTES} bytes")
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ManifestError(f"{p}: cannot read the manifest: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ManifestError(f"{p}: is not UTF-8 text: {exc.reason}") from None
    return parse_manifest(text, p)


def parse_manifest(text: str, path: Path) -> Manifest:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(f"{path}: not valid TOML: {exc}") from None
    try:
        return _parse(TomlTable(data, "", str(path)), path)
    except ManifestError:
        raise
    except ScenarioError as exc:  # the table reader's one line, as a manifest error
        raise ManifestError(str(exc)) from None


def _parse(root: TomlTable, path: Path) -> Manifest:
    scen = root.string("scenario", "")
    scenario = None if not scen else (path.parent / scen)
    clock = root.choice("clock", CLOCKS, "lockstep")
    speedup = root.number("speedup", 1.0, low=0.0)
    if clock == "lockstep" and speedup != 1.0:
        raise root.error("speedup", speedup, 'needs clock = "realtime" (lockstep has none)')
    loss = root.number("loss_timeout_s", LOSS_TIMEOUT_S, low=0.0)
    connect = root.number("connect_timeout_s", CONNECT_TIMEOUT_S, low=0.0)
    retransmit = root.number("retransmit_s", RETRANSMIT_S, low=0.0)
    exit_after = root.number("exit_after_s", EXIT_AFTER_S, low=0.0, low_open=False)

    hosts_t = root.table("hosts", required=True)
    hosts = {name: _address(hosts_t, name) for name in list(hosts_t.data)}
    if not hosts:
        raise root.error("hosts", {}, 'must name at least one host: name = "ADDRESS"')

    def host_of(t: TomlTable) -> str:
        name = t.string("host")
        if name not in hosts:
            raise t.error("host", name, f"must be one of [hosts]: {', '.join(sorted(hosts))}")
        return name

    fc_t = root.table("fusion_center", required=True)
    fc_host = host_of(fc_t)
    fc = FusionCenterPlace(
        host=fc_host,
        address=hosts[fc_host],
        bind=_address(fc_t, "bind", hosts[fc_host]),
        port=_port(fc_t, "port", 14560),
        truth_log_port=_port(fc_t, "truth_log_port", 14561),
    )
    if fc.port == fc.truth_log_port:
        raise fc_t.error("truth_log_port", fc.truth_log_port, "must differ from port")
    fc_t.finish()
    taken: dict[tuple[str, int], str] = {
        (fc.address, fc.port): "[fusion_center] port",
        (fc.address, fc.truth_log_port): "[fusion_center] truth_log_port",
    }
    vehicles: dict[int, VehiclePlace] = {}
    groups = root.tables("vehicles", required=True)
    for g in groups:
        host = host_of(g)
        agents = g.get("agents")
        ok = (
            isinstance(agents, list)
            and agents
            and all(
                isinstance(a, int) and not isinstance(a, bool) and 1 <= a <= 255 for a in agents
            )
        )
        if not ok:
            raise g.error("agents", agents, "must be a non-empty list of agent ids in 1..255")
        first = _port(g, "truth_port")
        if first + len(agents) - 1 > 65535:
            raise g.error("truth_port", first, f"leaves no room for {len(agents)} ports")
        bind = _address(g, "bind", hosts[host])
        for k, a in enumerate(agents):
            if a in vehicles:
                raise g.error("agents", agents, f"places agent {a} again (once in all)")
            where = (hosts[host], first + k)
            if where in taken:
                raise g.error(
                    "truth_port", first, f"gives agent {a} {where[0]}:{where[1]}, "
                    f"taken by {taken[where]}",
                )  # fmt: skip
            taken[where] = f"agent {a}'s truth port"
            vehicles[a] = VehiclePlace(a, host, hosts[host], bind, first + k)
        g.finish()
    root.finish()
    return Manifest(
        path=path,
        scenario=scenario,
        clock=clock,
        speedup=speedup,
        loss_timeout_s=loss,
        connect_timeout_s=connect,
        retransmit_s=retransmit,
        exit_after_s=exit_after,
        hosts=hosts,
        fusion_center=fc,
        vehicles=dict(sorted(vehicles.items())),
    )


def write_manifest(
    path: Path,
    hosts: dict[str, str],
    fusion_center: tuple[str, int, int],
    vehicles: list[tuple[str, list[int], int]],
    **settings: object,
) -> Path:
    """Write a manifest: ``fusion_center`` (host, port, truth_log_port), ``vehicles`` a list of
    (host, agent ids, first truth port), ``settings`` top-level keys (clock, scenario, ...).
    For tests and tools; the file is what a user would write."""
    lines = []
    for k, v in settings.items():
        lines.append(f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"')
    lines.append("\n[hosts]")
    lines += [f'{name} = "{addr}"' for name, addr in hosts.items()]
    h, port, tl = fusion_center
    lines += ["\n[fusion_center]", f'host = "{h}"', f"port = {port}", f"truth_log_port = {tl}"]
    for h, ids, first in vehicles:
        lines += ["\n[[vehicles]]", f'host = "{h}"', f"agents = {list(ids)}",
                  f"truth_port = {first}"]  # fmt: skip
    path.write_text("\n".join(lines) + "\n")
    return path
