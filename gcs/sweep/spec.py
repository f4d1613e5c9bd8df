"""A campaign's SPEC file: a base scenario, seeds, and a grid of scenario overrides.

```toml
scenario = "my.toml"        # optional: the embedded default otherwise
seeds = 50                  # runs per grid point, seeds derived from the scenario's
[grid]                      # every key a list; the campaign is their product × the seeds
total_time_s = [45.0, 50.0] # T; left out, each task searches its own T*
"sensing.measurement_sigma" = [0.05, 0.1]
"latency.one_way_ms" = [0.0, 20.0]
```

Only the keys of `OVERRIDES` may be swept; each names the scenario key it replaces and is
checked as the scenario checks it. `agents` sweeps N over generated scenarios
(`mqs scenario generate`), with the other overrides applied to each.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gcs.errors import MqsError
from gcs.limits import MAX_SCENARIO_BYTES, MAX_TOTAL_TIME_S
from gcs.robust_tstar import seeds as derived_seeds
from gcs.scenario import MAX_LATENCY_MS, Scenario, load_scenario, parse_scenario

MAX_TASKS = 1_000_000


class SpecError(MqsError):
    """A campaign SPEC is not valid."""


def _non_negative(v: float) -> bool:
    return v >= 0.0


def _positive(v: float) -> bool:
    return v > 0.0


def _part(part: str, field: str) -> Callable[[Scenario, Any], Scenario]:
    """Set ``field`` of the scenario's ``part`` (a frozen dataclass) to the value."""

    def apply(sc: Scenario, v: Any) -> Scenario:
        new = dataclasses.replace(getattr(sc, part), **{field: v})
        return dataclasses.replace(sc, **{part: new})

    return apply


def _latency_ok(v: float) -> bool:
    return 0.0 <= v <= MAX_LATENCY_MS


_LATENCY = f"0 … {MAX_LATENCY_MS:g} ms"


@dataclass(frozen=True)
class Override:
    """A sweepable key: what values it takes (``ok``, said in ``valid``) and how it changes a
    parsed scenario (``apply``; None for the keys a task reads itself: T and N)."""

    ok: Callable[[Any], bool]
    valid: str
    apply: Callable[[Scenario, Any], Scenario] | None
    kind: type = float


OVERRIDES: dict[str, Override] = {
    "total_time_s": Override(
        lambda v: 0 < v <= MAX_TOTAL_TIME_S, f"0 < T <= {MAX_TOTAL_TIME_S:g} s", None
    ),
    "agents": Override(lambda v: 4 <= v <= 4096, "an integer 4 … 4096", None, int),
    "sensing.measurement_sigma": Override(
        _non_negative, ">= 0", _part("noise", "measurement_sigma")
    ),
    "sensing.disturbance_accel_sigma_m_s2": Override(
        _non_negative, ">= 0", _part("noise", "disturbance_accel_sigma_m_s2")
    ),
    "filter.measurement_sigma": Override(_positive, "> 0", _part("filter", "measurement_sigma")),
    "filter.process_sigma": Override(_positive, "> 0", _part("filter", "process_sigma")),
    "safety.delta_m": Override(_positive, "> 0", _part("safety", "delta_m")),
    "safety.omega_max_rad_s": Override(_positive, "> 0", _part("safety", "omega_max_rad_s")),
    "latency.one_way_ms": Override(_latency_ok, _LATENCY, _part("latency", "one_way_ms")),
    "latency.jitter_ms": Override(_latency_ok, _LATENCY, _part("latency", "jitter_ms")),
}


@dataclass(frozen=True)
class Task:
    """One run of a campaign: a grid point (key → value, in SPEC order) and a seed."""

    point: tuple[tuple[str, Any], ...]
    seed_index: int
    seed: int

    @property
    def key(self) -> str:
        """A stable name: the same task in every run of the same SPEC (resuming)."""
        inputs = ",".join(f"{k}={v!r}" for k, v in self.point)
        return f"{inputs};seed#{self.seed_index}"


@dataclass(frozen=True)
class Campaign:
    source: str
    scenario_text: str  # the base scenario (its source names it in errors)
    scenario_source: str
    n_seeds: int
    grid: tuple[tuple[str, tuple[Any, ...]], ...]

    def tasks(self) -> list[Task]:
        base = parse_scenario(self.scenario_text, self.scenario_source)
        seeds = derived_seeds(base.seed, self.n_seeds)
        keys = [k for k, _ in self.grid]
        out = []
        for values in itertools.product(*(v for _, v in self.grid)):
            point = tuple(zip(keys, values, strict=True))
            out += [Task(point, i, s) for i, s in enumerate(seeds)]
        return out

    def digest(self) -> str:
        """What makes the campaign's rows: its scenario, seeds and grid (not the SPEC's name)."""
        what = f"{self.scenario_text}\n{self.n_seeds}\n{self.grid!r}".encode()
        return hashlib.sha256(what).hexdigest()

    def swept(self) -> list[str]:
        return [k for k, v in self.grid if len(v) > 1]


def _check_value(spec: str, key: str, value: Any) -> Any:
    o = OVERRIDES[key]
    if o.kind is int:
        good = isinstance(value, int) and not isinstance(value, bool)
    else:
        good = isinstance(value, int | float) and not isinstance(value, bool)
        good = good and math.isfinite(value)
    if not good or not o.ok(value):
        raise SpecError(f"{spec}: grid.{key} value {value!r}: must be {o.valid}")
    return o.kind(value)


def load_spec(path: str | Path) -> Campaign:
    """Parse and check a SPEC file; every error names the file and the key."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_SCENARIO_BYTES:
            raise SpecError(f"{p}: a SPEC file is at most {MAX_SCENARIO_BYTES} bytes")
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SpecError(f"{p}: cannot read the SPEC file: {exc.strerror}") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SpecError(f"{p}: not a valid TOML SPEC: {exc}") from None
    unknown = set(data) - {"scenario", "seeds", "grid"}
    if unknown:
        raise SpecError(f"{p}: unknown key {sorted(unknown)[0]!r}; valid: scenario, seeds, grid")
    scen = data.get("scenario")
    if scen is not None and not isinstance(scen, str):
        raise SpecError(f"{p}: scenario = {scen!r}: must be a file name (a string)")
    if scen is not None and not Path(scen).is_absolute():
        scen = str(p.parent / scen)  # relative to the SPEC, as a user would expect
    base = load_scenario(scen)
    n_seeds = data.get("seeds", 1)
    if isinstance(n_seeds, bool) or not isinstance(n_seeds, int) or not 1 <= n_seeds <= 100_000:
        raise SpecError(f"{p}: seeds = {n_seeds!r}: must be an integer 1 … 100000")
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise SpecError(f"{p}: grid must be a table of lists, written [grid]")
    checked = []
    for key, values in grid.items():
        if key not in OVERRIDES:
            raise SpecError(
                f"{p}: grid.{key} cannot be swept; valid keys: {', '.join(sorted(OVERRIDES))}"
            )
        if not isinstance(values, list) or not values:
            raise SpecError(f"{p}: grid.{key} = {values!r}: must be a non-empty list")
        checked.append((key, tuple(_check_value(str(p), key, v) for v in values)))
    n_tasks = n_seeds * math.prod(len(v) for _, v in checked)
    if n_tasks > MAX_TASKS:
        raise SpecError(f"{p}: {n_tasks} tasks; a campaign has at most {MAX_TASKS}")
    return Campaign(str(p), base.text, base.source, n_seeds, tuple(checked))
