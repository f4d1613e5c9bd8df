"""#23 item 5: the web viewer that `mqs run --serve` prints, opened in a real browser, shows
the run: Debian's Chromium, driven by playwright, loads the printed address; the browser
receives every entity the run logged, row for row, on the gRPC stream of the printed `url=`;
and the viewer does not crash.

Only public interfaces are used, of the page and of the libraries. What the browser received is
read with the Chrome DevTools Protocol (playwright's `new_cdp_session`): `Network.enable`, then
`Network.streamResourceContent` (documented, marked experimental) for the viewer's gRPC-web POST
to the `url=` address, which answers with the bytes received so far; the `Network.dataReceived`
events after it carry the rest, in their `data`. Those bytes are read with published formats
only: gRPC-web framing; the protobuf wire format, without Rerun's schema (every length-delimited
field, at any depth); and the Arrow IPC streams in those fields, as they are or LZ4-block
compressed (how Rerun sends them), read with pyarrow. Looking for the entity paths in the bytes
as received is not enough: LZ4 encodes some of them as back-references to earlier bytes, and they
are not there verbatim. The Arrow batches of the recording (the messages that name its recording
id; the blueprints travel on the same stream) hold their entity path in `rerun:entity_path`,
with the leading `/`, as the chunks of rerun's own reader do. They are compared, row for row,
with the `.rrd` the run saved at the same time (`--rrd`: the same recording stream as the one
served), read with that reader. A crash is seen where a user would see it: an uncaught error in
the page, or the page's console reporting a panic, a crash or a failed start. Nothing here looks
at pixels.

The browser is kept off the network: every host name but 127.0.0.1 resolves to nothing inside
Chromium (the page asks for web fonts and an examples list on the internet).
"""

from __future__ import annotations

import base64
import contextlib
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterable, Iterator
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import lz4.block
import pyarrow as pa
import pyarrow.ipc
import pytest
from engine_scenarios import edited_default
from google.protobuf import empty_pb2
from google.protobuf.message import DecodeError
from google.protobuf.unknown_fields import UnknownFieldSet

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
ARROW_IPC_CONTINUATION = b"\xff\xff\xff\xff"  # how every message of an Arrow IPC stream begins
# what the page's console says when the viewer panics or cannot start
CRASH_WORDS = re.compile(r"panic|crash|failed to start", re.IGNORECASE)

Contents = tuple[dict[str, list[int]], set[str]]


def _free_tcp_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _contents(batches: Iterable[pa.RecordBatch]) -> Contents:
    """What Rerun chunks as Arrow batches hold: {entity path: sorted steps of its rows on the
    `step` timeline}, and the set of entity paths with static data."""
    steps: dict[str, set[int]] = defaultdict(set)
    static: set[str] = set()
    for rb in batches:
        entity = rb.schema.metadata[b"rerun:entity_path"].decode()
        if ent.STEP in rb.schema.names:
            steps[entity].update(rb.column(ent.STEP).to_pylist())
        else:
            static.add(entity)
    return {e: sorted(s) for e, s in steps.items()}, static


def rrd_contents(path: Path) -> tuple[Contents, str]:
    """What the recording of an .rrd file holds (`_contents`), and its recording id."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    (recording,) = reader.recordings()
    chunks = reader.stream(store=recording)
    return _contents(c.to_record_batch() for c in chunks), recording.recording_id


def _lz4_block(src: bytes) -> bytes:
    """An LZ4 block (no size header) decompressed by the lz4 package (mcap's dependency);
    LZ4 expands at most 255-fold, which bounds the output."""
    return lz4.block.decompress(src, uncompressed_size=255 * len(src) + 16)


def _length_delimited(message: bytes) -> list[bytes]:
    """The length-delimited field values of a protobuf message read without its schema:
    parsed as an empty message, every field is an unknown field (protobuf's public
    `UnknownFieldSet`); DecodeError if the bytes are not a protobuf message."""
    holder = empty_pb2.Empty()
    holder.ParseFromString(message)
    return [f.data for f in UnknownFieldSet(holder) if f.wire_type == 2]


def _as_arrow(value: bytes) -> list[pa.RecordBatch] | None:
    """The record batches of `value` if it is an Arrow IPC stream, as is or as an LZ4 block."""
    candidates = [value]
    with contextlib.suppress(lz4.block.LZ4BlockError):
        candidates.append(_lz4_block(value))
    for data in candidates:
        if data.startswith(ARROW_IPC_CONTINUATION):
            with contextlib.suppress(pa.ArrowInvalid):
                return list(pa.ipc.open_stream(data))
    return None


def _arrow_batches(message: bytes) -> list[pa.RecordBatch]:
    """Every Arrow record batch in a protobuf message: in its length-delimited fields, at any
    depth (a field that does not read as a message is a string or bytes)."""
    batches = []
    for value in _length_delimited(message):
        found = _as_arrow(value)
        if found is None:
            with contextlib.suppress(DecodeError):
                found = _arrow_batches(value)
        batches += found or []
    return batches


def _grpc_web_messages(body: bytes) -> Iterator[bytes]:
    """The messages of a gRPC-web response body: frames of a flag byte and a 4-byte big-endian
    length; flag 0 is a message, 0x80 the trailers. A frame still arriving is left out."""
    i = 0
    while i + 5 <= len(body):
        flag, n = body[i], int.from_bytes(body[i + 1 : i + 5], "big")
        if i + 5 + n > len(body):
            return
        if flag == 0:
            yield body[i + 5 : i + 5 + n]
        i += 5 + n


def wire_contents(bodies: Iterable[bytes], recording_id: str) -> Contents:
    """What the gRPC-web response bodies carried of the recording `recording_id`
    (`_contents`): the batches of every message that names it."""
    rid = recording_id.encode()
    return _contents(
        rb
        for body in bodies
        for message in _grpc_web_messages(body)
        if rid in message
        for rb in _arrow_batches(message)
        if b"rerun:entity_path" in (rb.schema.metadata or {})
    )


class GrpcWebCapture:
    """The bodies of a page's POST responses from `origin`, as its browser received them, by
    the Chrome DevTools Protocol: `Network.streamResourceContent` once the response's headers
    are in (its `bufferedData`: the bytes until then), then the `data` of each
    `Network.dataReceived` of the request."""

    def __init__(self, page, origin: str) -> None:
        self.origin = origin
        self.posts: dict[str, str] = {}  # request id: URL
        self.statuses: dict[str, int] = {}
        self.failures: list[str] = []
        self._buffered: dict[str, bytes] = {}
        self._streamed: dict[str, bytearray] = defaultdict(bytearray)
        self._cdp = page.context.new_cdp_session(page)
        self._cdp.on("Network.requestWillBeSent", self._on_request)
        self._cdp.on("Network.responseReceived", self._on_response)
        self._cdp.on("Network.dataReceived", self._on_data)
        self._cdp.on("Network.loadingFailed", self._on_failed)
        self._cdp.send("Network.enable")

    def bodies(self) -> list[bytes]:
        return [self._buffered[r] + self._streamed[r] for r in self.posts if r in self._buffered]

    def _on_request(self, event) -> None:
        request = event["request"]
        if request["method"] == "POST" and request["url"].startswith(self.origin + "/"):
            self.posts[event["requestId"]] = request["url"]

    def _on_response(self, event) -> None:
        from playwright.sync_api import Error

        rid = event["requestId"]
        if rid not in self.posts:
            return
        self.statuses[rid] = event["response"]["status"]
        try:
            answer = self._cdp.send("Network.streamResourceContent", {"requestId": rid})
        except Error as e:
            self.failures.append(f"streamResourceContent: {e}")
            return
        # data streamed while this call was under way is in _streamed already: it comes after
        self._buffered[rid] = base64.b64decode(answer["bufferedData"])

    def _on_data(self, event) -> None:
        if event["requestId"] in self.posts and event.get("data"):
            self._streamed[event["requestId"]] += base64.b64decode(event["data"])

    def _on_failed(self, event) -> None:
        if event["requestId"] in self.posts:
            self.failures.append(f"{self.posts[event['requestId']]}: {event['errorText']}")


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


def _difference(sent: Contents, seen: Contents) -> str:
    """What the browser lacks (or has too much of)."""
    (s_steps, s_static), (v_steps, v_static) = sent, seen
    missing = sorted(set(s_steps) - set(v_steps)) + sorted(s_static - v_static)
    rows = {e: f"{len(v_steps[e])} of {len(s)} sent" for e, s in s_steps.items()
            if e in v_steps and v_steps[e] != s}  # fmt: skip
    extra = sorted((set(v_steps) - set(s_steps)) | (v_static - s_static))
    return f"missing entities {missing}; rows differ {rows}; entities never sent {extra}"


def test_the_served_viewer_in_a_browser_receives_every_entity_of_the_run(served_run, browser_page):
    url, sent_rrd, out = served_run
    assert f"flew T = {T_S}.000 s: {100 * T_S + 1}/{100 * T_S + 1} steps" in out, out
    sent, recording_id = rrd_contents(sent_rrd)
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
    capture = GrpcWebCapture(browser_page, "http://" + urlparse(grpc).netloc)
    crashes: list[str] = []
    browser_page.on("pageerror", lambda e: crashes.append(f"uncaught: {e}"))
    browser_page.on(
        "console",
        lambda m: (
            crashes.append(f"console: {m.text[:2000]}")
            if m.type == "error" and CRASH_WORDS.search(m.text)
            else None
        ),
    )
    browser_page.goto(url, timeout=60_000)
    seen, deadline = None, time.monotonic() + 120
    while seen != sent and not crashes and time.monotonic() < deadline:
        browser_page.wait_for_timeout(2_000)
        seen = wire_contents(capture.bodies(), recording_id)
    # the page checks the viewer for a panic once a second: give it time to take in the data
    browser_page.wait_for_timeout(3_000)
    assert not crashes, f"the viewer crashed: {crashes}"
    assert capture.posts, f"the viewer never asked {grpc} for the stream"
    assert seen == sent, (
        f"{_difference(sent, seen)} (POSTs {list(capture.posts.values())}, answered "
        f"{list(capture.statuses.values())}, failures {capture.failures})"
    )
