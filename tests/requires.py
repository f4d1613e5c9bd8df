"""Tests that need something beyond mqs's own dependencies: `@pytest.mark.requires(NAME, ...)`.

Each NAME is a key of `REQUIREMENTS`, which says how to tell whether it is there and how to
install it. A test whose requirement is missing skips, and its reason names what is missing
and how to get it. In CI (`MQS_CI_REQUIRE=1`, exported by `.ci/run`, which installs every
Debian package named here) a marked test that skips, for that or any other reason, fails
instead: CI cannot go green by not running them.

tests/conftest.py imports the hooks below; tests/test_requires.py tests them.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

#: set to 1 by .ci/run: a skip of a test marked `requires` is a failure
CI_ENV = "MQS_CI_REQUIRE"


@dataclass(frozen=True)
class Requirement:
    """Something a test needs: `found()` says whether it is there; `what` names it and how to
    install it, for the skip's reason; `debian` is the Debian package .ci/run installs."""

    found: Callable[[], bool]
    what: str
    debian: str | None = None


def mavproxy_executable() -> str | None:
    """MAVProxy's script in this venv (the test extra installs it), or None."""
    return shutil.which("mavproxy.py", path=str(Path(sys.executable).parent))


@functools.cache
def _netns_allowed() -> bool:
    from netns_hosts import why_no_netns  # tests/netns_hosts.py: tries `ip netns add`

    return why_no_netns() is None


def _module(name: str) -> Callable[[], bool]:
    return lambda: importlib.util.find_spec(name) is not None


_TEST_EXTRA = "in this venv: pip install -e '.[test]'"

REQUIREMENTS: dict[str, Requirement] = {
    "chromium": Requirement(
        lambda: shutil.which("chromium") is not None,
        "the chromium executable (Debian package chromium: apt-get install chromium)",
        debian="chromium",
    ),
    "playwright": Requirement(
        _module("playwright"), f"the Python package playwright {_TEST_EXTRA}"
    ),
    "mavproxy": Requirement(
        lambda: mavproxy_executable() is not None,
        f"MAVProxy's mavproxy.py beside {sys.executable} (the Python package MAVProxy "
        f"{_TEST_EXTRA})",
    ),
    "iproute2": Requirement(
        lambda: _netns_allowed(),
        "network namespaces: root and the ip command (Debian package iproute2: apt-get "
        "install iproute2)",
        debian="iproute2",
    ),
    "nftables": Requirement(
        lambda: shutil.which("nft") is not None,
        "the nft command (Debian package nftables: apt-get install nftables)",
        debian="nftables",
    ),
    "mavsdk": Requirement(
        _module("mavsdk"), f"the Python package mavsdk (MAVSDK's binding) {_TEST_EXTRA}"
    ),
    "distributed": Requirement(
        _module("distributed"), f"the Python package dask[distributed] {_TEST_EXTRA}"
    ),
}


def required_in_ci() -> bool:
    return os.environ.get(CI_ENV) == "1"


def _names(item: pytest.Item) -> list[str]:
    return [name for mark in item.iter_markers("requires") for name in mark.args]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark skipped each test whose requirements are not all there (so no fixture of it is set
    up), naming what is missing. A `requires` mark with no name, or a name not in
    REQUIREMENTS, stops the run."""
    found: dict[str, bool] = {}
    for item in items:
        for mark in item.iter_markers("requires"):
            unknown = [n for n in mark.args if n not in REQUIREMENTS]
            if not mark.args or unknown or mark.kwargs:
                raise pytest.UsageError(
                    f"{item.nodeid}: @pytest.mark.requires{tuple(mark.args)!r}: name one or "
                    f"more of {sorted(REQUIREMENTS)} (tests/requires.py)"
                )
        names = dict.fromkeys(_names(item))
        for n in names:
            if n not in found:
                found[n] = REQUIREMENTS[n].found()
        missing = [REQUIREMENTS[n].what for n in names if not found[n]]
        if missing:
            item.add_marker(pytest.mark.skip(reason="needs " + "; and ".join(missing)))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    """Under MQS_CI_REQUIRE=1, a skipped test marked `requires` is reported failed."""
    report = yield
    if report.skipped and required_in_ci() and _names(item) and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.outcome = "failed"
        marked = ", ".join(repr(n) for n in dict.fromkeys(_names(item)))
        report.longrepr = f"{reason} -- {CI_ENV}=1: a test marked requires({marked}) may not skip"
    return report
