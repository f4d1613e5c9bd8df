"""Fuzz the file parsers: garbage and damaged logs into `gcs.logbook.reader.open_log` (and
everything a reader then reads from them), garbage and damaged scenarios into
`gcs.scenario.parse_scenario`. Only the documented one-line errors may come out: `LogError`
for logs, `ScenarioError` for scenarios.

The quick suite feeds each a seeded share of inputs; the slow suite 100 000 each.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs.errors import LogError, ScenarioError
from gcs.logbook.reader import open_log
from gcs.logbook.runlog import RunLog
from gcs.logbook.topics import Direction
from gcs.scenario import default_scenario_text, parse_scenario
from mavwire import codec
from mavwire.domain import RelativeMeasurement, Tick
from mavwire.link import Link

pytestmark = pytest.mark.timeout(600)

N_INPUTS = 100_000
QUICK = {"log": 1_500, "scenario": 3_000}


# --- logs -----------------------------------------------------------------------------------


class _NoTransport:
    address = ("127.0.0.1", 0)

    def close(self) -> None:
        pass


def _small_log(path: Path) -> bytes:
    """A real mqs log with every kind of record, small enough to damage 100 000 times."""
    tx = Link(_NoTransport(), 4, 1, None)  # type: ignore[arg-type]
    rng = np.random.default_rng(1)
    with RunLog(path, chunk_size=1024) as log:
        for k in range(6):
            m = RelativeMeasurement(4, 1, k * 10_000, (0, 1), rng.standard_normal((2, 3)))
            log.datagram(Direction.IN, 4, tx.pack([codec.encode_relative_measurement(m)]), k)
            tick = Tick(k, k * 10_000, 10_000)
            log.datagram(Direction.OUT, 4, tx.pack([codec.encode_tick(tick)]), k * 10_000_000)
            log.estimate(k, k * 10_000_000, rng.standard_normal((3, 4, 8)), np.ones((3, 4, 8)))
        log.close(result={"steps_run": 6, "safety": {"ok": True}, "feasible": True})
    return path.read_bytes()


def _damaged(rng: np.random.Generator, good: bytes) -> bytes:
    """Random bytes, the MCAP magic then random, or the good log cut, flipped or overwritten
    (mostly near the end, where the footer and summary the reader parses first live)."""
    r = rng.random()
    if r < 0.1:
        return rng.bytes(int(rng.integers(0, 2000)))
    if r < 0.2:
        return good[:8] + rng.bytes(int(rng.integers(0, 2000)))
    if r < 0.3:
        return good[: int(rng.integers(0, len(good)))]
    b = bytearray(good)
    tail = rng.random() < 0.7
    for _ in range(int(rng.integers(1, 6))):
        lo = len(b) // 2 if tail else 0
        at = int(rng.integers(lo, len(b)))
        if rng.random() < 0.6:
            b[at] ^= 1 << int(rng.integers(8))
        else:
            n = int(rng.integers(1, 16))
            b[at : at + n] = rng.bytes(min(n, len(b) - at))
    if rng.random() < 0.05:
        b += rng.bytes(int(rng.integers(1, 100)))
    return bytes(b)


def _read_everything(path: Path) -> int:
    """Open a log and read every part a consumer reads; the number of items read."""
    n = 0
    with open_log(path) as log:
        topics = log.topics()
        log.statistics()
        for _ in log.frames():
            n += 1
        json_topics = [t for t in topics if not t.startswith("/mavlink/")]
        for t in json_topics:
            try:
                for _ in log.json(t):
                    n += 1
            except LogError as e:
                if "is not JSON" not in str(e):
                    raise
        for _ in log.raw_messages(topics):
            n += 1
        n += len(log.metadata()) + len(log.attachments())
    return n


@pytest.mark.parametrize(
    "n_inputs", [QUICK["log"], pytest.param(N_INPUTS, marks=pytest.mark.slow, id="100k")]
)
def test_damaged_logs_give_only_log_errors(tmp_path, n_inputs):
    good = _small_log(tmp_path / "good.mcap")
    assert _read_everything(tmp_path / "good.mcap") > 20
    rng = np.random.default_rng(4242)
    path = tmp_path / "fuzz.mcap"
    outcomes = {"read": 0, "refused": 0}
    reasons: set[str] = set()
    for _ in range(n_inputs):
        path.write_bytes(_damaged(rng, good))
        try:
            _read_everything(path)
            outcomes["read"] += 1
        except LogError as e:
            msg = str(e)
            assert "\n" not in msg and str(path) in msg, msg
            reasons.add(msg.split(":")[0].replace(str(path), "LOG"))
            outcomes["refused"] += 1
    assert outcomes["read"] > 0 and outcomes["refused"] > n_inputs // 2, outcomes


def test_a_directory_and_a_missing_path_are_log_errors(tmp_path):
    for p in (tmp_path, tmp_path / "missing.mcap"):
        with pytest.raises(LogError, match=str(p)):
            open_log(p)


# --- scenarios ------------------------------------------------------------------------------


def _compact_default() -> list[str]:
    """The default scenario's lines without comments or blank lines (smaller to parse)."""
    lines = []
    for line in default_scenario_text().splitlines():
        code = line.split("#", 1)[0].rstrip() if '"' not in line.split("#", 1)[0] else line
        if code.strip():
            lines.append(code)
    return lines


HOSTILE_VALUES = (
    "nan",
    "inf",
    "-inf",
    "1e308",
    "-1",
    "0",
    "0.0",
    "-0.0",
    "1e30",
    "-1e30",
    "99999999999999999999",
    "9223372036854775807",
    '"x"',
    '""',
    "true",
    "[]",
    "[1, 2]",
    "[nan, 1]",
    "[1e30, 1e30, 1e30]",
    "[[1]]",
    "{a = 1}",
    "1979-05-27",
    "0x10",
)


def _mutated_scenario(rng: np.random.Generator, lines: list[str]) -> str:
    out = list(lines)
    for _ in range(int(rng.integers(1, 4))):
        if not out:
            break
        i = int(rng.integers(len(out)))
        r = rng.random()
        key, eq, _ = out[i].partition("=")
        if r < 0.5 and eq:
            out[i] = f"{key}= {HOSTILE_VALUES[int(rng.integers(len(HOSTILE_VALUES)))]}"
        elif r < 0.6:
            del out[i]
        elif r < 0.7:
            out.insert(i, out[i])  # a duplicated key or table
        elif r < 0.8 and eq:
            out[i] = f"{key.rstrip()}x {eq}{out[i].partition('=')[2]}"  # an unknown key
        elif r < 0.9:
            s = out[i]
            at = int(rng.integers(len(s) + 1))
            out[i] = s[:at] + rng.bytes(int(rng.integers(1, 4))).decode("latin-1") + s[at:]
        else:
            out = out[: int(rng.integers(len(out) + 1))]
    return "\n".join(out) + "\n"


def _random_text(rng: np.random.Generator) -> str:
    alphabet = 'abcz_=[]{}.,"#\n 0123456789-+e'
    n = int(rng.integers(0, 200))
    return "".join(alphabet[int(i)] for i in rng.integers(len(alphabet), size=n))


@pytest.mark.parametrize(
    "n_inputs", [QUICK["scenario"], pytest.param(N_INPUTS, marks=pytest.mark.slow, id="100k")]
)
def test_damaged_scenarios_give_only_scenario_errors(n_inputs):
    lines = _compact_default()
    assert parse_scenario("\n".join(lines), "compact.toml").n_agents == 8
    rng = np.random.default_rng(77)
    valid = refused = 0
    for k in range(n_inputs):
        r = rng.random()
        if r < 0.3:
            text = _random_text(rng)
        elif r < 0.35:
            text = rng.bytes(int(rng.integers(0, 200))).decode("latin-1")
        else:
            text = _mutated_scenario(rng, lines)
        try:
            parse_scenario(text, f"fuzz{k}.toml")
            valid += 1
        except ScenarioError as e:
            msg = str(e)
            assert msg.startswith(f"fuzz{k}.toml: ") and msg.strip(), msg
            refused += 1
    assert valid > 0 and refused > n_inputs // 2, (valid, refused)


# The structured part: hypothesis draws a value for one numeric key at a time, derandomized
# so CI sees the same examples every run.
NUMERIC_KEYS = [
    (i, line.partition("=")[0].strip())
    for i, line in enumerate(_compact_default())
    if "=" in line
    and line.partition("=")[2].strip()[:1] in "-0123456789"
    and not line.partition("=")[2].strip().startswith("[")
]


@settings(
    derandomize=True,
    max_examples=400,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    which=st.integers(0, len(NUMERIC_KEYS) - 1),
    value=st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-(2**70), 2**70),
        st.sampled_from([0, 1, -1, 1e-300, 1e300]),
    ),
)
def test_any_number_for_any_numeric_key_parses_or_is_a_scenario_error(which, value):
    lines = _compact_default()
    i, key = NUMERIC_KEYS[which]
    if isinstance(value, float) and not math.isfinite(value):
        text_value = {math.inf: "inf", -math.inf: "-inf"}.get(value, "nan")
    else:
        text_value = repr(value)
    lines[i] = f"{key} = {text_value}"
    try:
        sc = parse_scenario("\n".join(lines), "h.toml")
    except ScenarioError as e:
        assert key in str(e) or "h.toml" in str(e)
        return
    assert sc.dt_s > 0 and math.isfinite(sc.dt_s)
