"""#23 item 5: the web viewer that `mqs run --serve` prints, opened in a real browser, shows
the run: Debian's Chromium, driven by playwright, loads the printed address, and the viewer's
own store ends up holding every entity the run logged, row for row.

How the viewer is asked what it holds: the served page keeps its Rerun `WebHandle` as
`window._handle`, and `WebHandle.save_recording()` encodes the viewer's active recording as
RRD bytes. Those bytes are read back with rerun's own reader (`rerun.chunk.RrdReader`) and
compared with the `.rrd` the run saved at the same time (`--rrd`: the same recording stream
as the one served). The browser's traffic is checked too: the viewer must have read the
stream from the gRPC address in the printed `url=`. Nothing here looks at pixels.

The browser is kept off the network: every host name but 127.0.0.1 resolves to nothing inside
Chromium (the page asks for web fonts and an examples list on the internet).
"""

from __future__ import annotations

import base64
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import pytest
from engine_scenarios import edited_default

from gcs.viz import entities as ent

pytestmark = [
    pytest.mark.slow,
    pytest.mark.requires("chromium", "playwright"),
    pytest.mark.timeout(240),
    # the run's .rrd is read while the run still serves: its file sink writes the footer at exit
    pytest.mark.filterwarnings("ignore:RRD file has no footer:rerun.error_utils.RerunWarning"),
]

T_S = 10  # the short scenario flies T = 10 s: 1001 steps, in a few seconds
N_AGENTS = 8
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",  # WebGL in software: the viewer draws with wgpu on WebGL 2
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
]
# the viewer's active recording as base64 RRD bytes; null while it has none
SAVE_RECORDING_JS = """() => {
  let bytes;
  try { bytes = window._handle.save_recording(); } catch (e) { return null; }
  let s = "";
  for (let i = 0; i < bytes.length; i += 0x8000)
    s += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
  return btoa(s);
}"""


def _free_tcp_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def rrd_contents(path: Path) -> tuple[dict[str, list[int]], set[str]]:
    """What a recording holds: {entity path: sorted steps of its rows on the `step` timeline},
    and the set of entity paths with static data. Raises ValueError on a file without a
    recording store (a viewer that has received nothing yet saves one)."""
    from rerun.chunk import RrdReader

    steps: dict[str, set[int]] = defaultdict(set)
    static: set[str] = set()
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        entity = rb.schema.metadata[b"rerun:entity_path"].decode()
        if ent.STEP in rb.schema.names:
            steps[entity].update(rb.column(ent.STEP).to_pylist())
        else:
            static.add(entity)
    return {e: sorted(s) for e, s in steps.items()}, static


@pytest.fixture
def served_run(tmp_path) -> Iterator[tuple[str, Path, str]]:
    """`mqs run --engine fast --serve --keep-serving --rrd sent.rrd` of the short scenario,
    finished and still serving: (the printed browser address, the saved .rrd, the run's
    stdout). SIGINT ends it afterwards (SIGKILL if it does not go)."""
    scenario = tmp_path / "short.toml"
    scenario.write_text(edited_default())
    sent = tmp_path / "sent.rrd"
    grpc_port, web_port = _free_tcp_ports(2)
    cmd = [sys.executable, "-m", "gcs.cli", "run", "--engine", "fast", "--scenario",
           str(scenario), "--T", str(T_S), "--no-log", "--rrd", str(sent), "--serve",
           "--keep-serving", "--grpc-port", str(grpc_port),
           "--web-port", str(web_port)]  # fmt: skip
    out_path, err_path = tmp_path / "out.txt", tmp_path / "err.txt"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while "still serving" not in err_path.read_text():
            assert proc.poll() is None, f"mqs run ended early: {err_path.read_text()}"
            assert time.monotonic() < deadline, f"mqs run never served: {err_path.read_text()}"
            time.sleep(0.2)
        printed = re.search(r"Rerun web viewer: (http\S+)", err_path.read_text())
        assert printed, f"mqs run printed no browser address: {err_path.read_text()}"
        yield printed.group(1), sent, out_path.read_text()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=30)


@pytest.fixture
def browser_page():
    """A playwright page in Debian's Chromium with a fresh profile, removed afterwards."""
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="mqs-chromium-")
    try:
        with sync_playwright() as pw:
            context = pw.chromium.launch_persistent_context(
                profile,
                executable_path=shutil.which("chromium"),  # Debian's: no browser download
                headless=True,
                args=CHROMIUM_ARGS,
                timeout=60_000,
            )
            try:
                yield context.pages[0] if context.pages else context.new_page()
            finally:
                context.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def _viewer_recording(page, into: Path) -> tuple[dict[str, list[int]], set[str]] | None:
    """What the viewer holds now, or None while it holds no recording."""
    b64 = page.evaluate(SAVE_RECORDING_JS)
    if not b64:
        return None
    into.write_bytes(base64.b64decode(b64))
    try:
        return rrd_contents(into)
    except ValueError:  # a store with nothing in it yet
        return None


def _difference(sent, seen, page) -> str:
    """What the viewer lacks (or has too much of), and its panic message if it crashed."""
    from playwright.sync_api import Error

    try:
        panic = page.evaluate(
            "() => window._handle?.has_panicked() && window._handle.panic_message()"
        )
    except Error:  # the page itself is gone
        panic = None
    if panic:
        return f"the viewer crashed: {panic}"
    if seen is None:
        return "the viewer holds no recording"
    (s_steps, s_static), (v_steps, v_static) = sent, seen
    missing = sorted(set(s_steps) - set(v_steps)) + sorted(s_static - v_static)
    rows = {e: f"{len(v_steps[e])} of {len(s)} sent" for e, s in s_steps.items()
            if e in v_steps and v_steps[e] != s}  # fmt: skip
    extra = sorted((set(v_steps) - set(s_steps)) | (v_static - s_static))
    return f"missing entities {missing}; rows differ {rows}; entities never sent {extra}"


def test_the_served_viewer_in_a_browser_receives_every_entity_of_the_run(
    served_run, browser_page, tmp_path
):
    url, sent_rrd, out = served_run
    assert f"flew T = {T_S}.000 s: {100 * T_S + 1}/{100 * T_S + 1} steps" in out, out
    sent = rrd_contents(sent_rrd)
    steps, static = sent
    # the run logged the names it is known by, over the whole flight
    all_steps = list(range(100 * T_S + 1))
    for name in (ent.TRACKING, ent.ESTIMATION, ent.ROTORS, ent.ATTITUDE):
        for i in range(N_AGENTS):
            assert steps.get("/" + ent.agent_entity(name, i)) == all_steps, (name, i)
    for name in (ent.AGENTS_TRUE, ent.AGENTS_ESTIMATE, ent.SENSING_GRAPH, ent.TRAILS):
        assert steps.get("/" + name, [])[-1:] == [100 * T_S], name
    assert "/" + ent.OBSTACLES_BOXES not in static | set(steps)  # the short scenario has none
    assert "/" + ent.WAYPOINTS in static

    grpc = parse_qs(urlparse(url).query)["url"][0]  # rerun+http://127.0.0.1:PORT/relay
    grpc_origin = "http://" + urlparse(grpc).netloc
    streamed = []
    browser_page.on(
        "response",
        lambda r: (
            streamed.append(r.status)
            if r.url.startswith(grpc_origin + "/") and r.request.method == "POST"
            else None
        ),
    )
    browser_page.goto(url, timeout=60_000)
    browser_page.wait_for_function("() => window._handle !== undefined", timeout=90_000)
    seen, deadline = None, time.monotonic() + 120
    while seen != sent and time.monotonic() < deadline:
        browser_page.wait_for_timeout(2_000)
        seen = _viewer_recording(browser_page, tmp_path / "seen.rrd")
    assert 200 in streamed, f"the viewer never read {grpc} (POST answers: {streamed})"
    assert seen == sent, _difference(sent, seen, browser_page)
