"""Hosts for tests: Linux network namespaces joined by veth pairs to a bridge, created and
removed by the test, and the SITL processes a manifest places on them.

Every namespace is named after this process (``mqs<pid>-<role>``), the bridge lives in a
namespace of its own (nothing is added to the test's own network), and addresses come from
10.77.0.0/24 inside them only. `Hosts.close` (a context manager's exit) kills every process
still inside our namespaces, deletes the nftables tables added, then the namespaces, whatever
happened; every wait is bounded.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

SUBNET = "10.77.0"
NFT_TABLE = "mqsloss"
_CMD_TIMEOUT_S = 20.0


def _run(args: list[str], check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=_CMD_TIMEOUT_S, check=check)


def why_no_netns() -> str | None:
    """Why namespaces cannot be made here (None: they can), naming what is missing."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); run the test as root"
    if shutil.which("ip") is None:
        return "the `ip` command is missing: install Debian's iproute2"
    probe = f"mqs{os.getpid()}-probe"
    try:
        out = _run(["ip", "netns", "add", probe], check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"`ip netns add` failed: {exc}"
    if out.returncode != 0:
        return f"`ip netns add` is not allowed here: {out.stderr.strip()}"
    _run(["ip", "netns", "del", probe], check=False)
    return None


def has_netem(ns: str) -> bool:
    """Whether this kernel knows the netem qdisc (this one does not)."""
    out = _run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "lo", "root", "netem",
                "delay", "1ms"], check=False)  # fmt: skip
    _run(["ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", "lo", "root"], check=False)
    return out.returncode == 0


class Hosts:
    """Namespaces ``roles`` (e.g. ground, hostA, hostB) on one bridge; role -> address."""

    def __init__(self, roles: list[str]) -> None:
        tag = f"mqs{os.getpid()}"
        self.ns = {r: f"{tag}-{r}" for r in roles}
        self.bridge_ns = f"{tag}-br"
        self.addr = {r: f"{SUBNET}.{k + 1}" for k, r in enumerate(roles)}
        self.dev = "eth0"  # each host's interface
        self.procs: list[subprocess.Popen] = []
        self.nft: set[str] = set()
        self._made: list[str] = []

    def __enter__(self) -> Hosts:
        try:
            self._make()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _make(self) -> None:
        br = self.bridge_ns
        _run(["ip", "netns", "add", br])
        self._made.append(br)
        _run(["ip", "-n", br, "link", "add", "br0", "type", "bridge"])
        _run(["ip", "-n", br, "link", "set", "br0", "up"])
        for k, (role, ns) in enumerate(self.ns.items()):
            _run(["ip", "netns", "add", ns])
            self._made.append(ns)
            side = f"v{k}"
            _run(["ip", "-n", br, "link", "add", side, "type", "veth", "peer", "name", self.dev,
                  "netns", ns])  # fmt: skip
            _run(["ip", "-n", br, "link", "set", side, "master", "br0", "up"])
            _run(["ip", "-n", ns, "addr", "add", f"{self.addr[role]}/24", "dev", self.dev])
            _run(["ip", "-n", ns, "link", "set", self.dev, "up"])
            _run(["ip", "-n", ns, "link", "set", "lo", "up"])
        # the bridge forwards once its ports are up; wait until ground reaches every host
        first = next(iter(self.ns))
        for role in self.ns:
            deadline = time.monotonic() + 10
            while True:
                out = _run(["ip", "netns", "exec", self.ns[first], "ping", "-c", "1", "-W", "1",
                            self.addr[role]], check=False)  # fmt: skip
                if out.returncode == 0 or shutil.which("ping") is None:
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{role} ({self.addr[role]}) unreachable: {out.stdout}")
                time.sleep(0.2)

    # --- processes ---------------------------------------------------------------------------

    def start(self, role: str, args: list[str], **kw) -> subprocess.Popen:
        """``python -m gcs ARGS`` inside host ``role``, in a session of its own."""
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        p = subprocess.Popen(
            ["ip", "netns", "exec", self.ns[role], sys.executable, "-m", "gcs", *args],
            env=env,
            start_new_session=True,
            **kw,
        )
        self.procs.append(p)
        return p

    def link(self, role: str, up: bool) -> None:
        _run(["ip", "-n", self.ns[role], "link", "set", self.dev, "up" if up else "down"])

    # --- kernel loss ---------------------------------------------------------------------------

    def drop(self, role: str, match: str, percent: int, name: str) -> None:
        """Drop ``percent`` % of the datagrams ``match`` (an nft match, e.g. "udp dport 14560")
        on host ``role``'s input hook, counted by nftables under the comment ``name``."""
        rules = (
            f"table inet {NFT_TABLE} {{\n chain input {{\n"
            "  type filter hook input priority 0; policy accept;\n"
            f'  {match} numgen random mod 100 < {percent} counter drop comment "{name}"\n'
            " }\n}\n"
        )
        out = subprocess.run(
            ["ip", "netns", "exec", self.ns[role], "nft", "-f", "-"],
            input=rules, capture_output=True, text=True, timeout=_CMD_TIMEOUT_S,
        )  # fmt: skip
        if out.returncode:
            raise RuntimeError(f"nft on {role}: {out.stderr.strip()}")
        self.nft.add(role)

    def dropped(self, role: str, name: str) -> int:
        """Packets nftables dropped on host ``role`` so far by the rule ``name``."""
        out = _run(["ip", "netns", "exec", self.ns[role], "nft", "-j", "list", "table", "inet",
                    NFT_TABLE])  # fmt: skip
        total = 0
        for item in json.loads(out.stdout)["nftables"]:
            rule = item.get("rule", {})
            if rule.get("comment") != name:
                continue
            for expr in rule.get("expr", []):
                if "counter" in expr:
                    total += expr["counter"]["packets"]
        return total

    # --- teardown ------------------------------------------------------------------------------

    def close(self) -> None:
        for p in self.procs:  # ours: SIGTERM, then SIGKILL what is left
            if p.poll() is None:
                _signal(p, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal(p, signal.SIGKILL)
                p.wait(timeout=10)
        for ns in self._made:  # anything still inside our namespaces was started by us
            out = _run(["ip", "netns", "pids", ns], check=False)
            for pid in out.stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
        for role in self.nft:
            _run(["ip", "netns", "exec", self.ns[role], "nft", "delete", "table", "inet",
                  NFT_TABLE], check=False)  # fmt: skip
        for ns in reversed(self._made):
            _run(["ip", "netns", "del", ns], check=False)
        self._made.clear()


def _signal(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)  # the session it leads: its children too
    except ProcessLookupError:
        pass


def leftover_namespaces() -> list[str]:
    out = _run(["ip", "netns", "list"], check=False)
    tag = f"mqs{os.getpid()}-"
    return [line.split()[0] for line in out.stdout.splitlines() if line.startswith(tag)]


def read_json(path: Path) -> dict:
    return json.loads(path.read_text())
