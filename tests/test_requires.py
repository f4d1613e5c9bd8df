"""`@pytest.mark.requires(...)` (tests/requires.py): a missing requirement skips and says what
is missing; under MQS_CI_REQUIRE=1 a marked test that skips fails; .ci/run installs every
Debian package a requirement names. Each case runs pytest on a small test file."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from requires import CI_ENV, REQUIREMENTS, Requirement

ROOT = Path(__file__).resolve().parents[1]

CONFTEST = """
from requires import (
    pytest_collection_modifyitems,
    pytest_runtest_makereport,
)
"""
INI = """
[pytest]
addopts = -ra --strict-markers -p no:cacheprovider
markers =
    requires(name, ...): as in pyproject.toml
"""
TESTS = """
import pytest

@pytest.mark.requires("absent")
def test_needs_the_absent_one():
    raise AssertionError("ran without its requirement")

@pytest.mark.requires("present")
def test_needs_the_present_one():
    pass

@pytest.mark.requires("present")
def test_marked_and_skips_itself():
    pytest.skip("the test's own reason")

def test_unmarked_and_skips_itself():
    pytest.skip("an unmarked skip")
"""


@pytest.fixture
def suite(pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch) -> pytest.Pytester:
    monkeypatch.setitem(
        REQUIREMENTS, "absent", Requirement(lambda: False, "the absent one (apt-get install it)")
    )
    monkeypatch.setitem(REQUIREMENTS, "present", Requirement(lambda: True, "the present one"))
    monkeypatch.delenv(CI_ENV, raising=False)
    pytester.makeconftest(CONFTEST)
    pytester.makeini(INI)
    pytester.makepyfile(test_suite=TESTS)
    return pytester


def test_a_missing_requirement_skips_and_names_what_to_install(suite) -> None:
    result = suite.runpytest()
    result.assert_outcomes(passed=1, skipped=3)
    result.stdout.fnmatch_lines(
        ["SKIPPED * test_suite.py:*: needs the absent one (apt-get install it)"]
    )


def test_under_the_ci_flag_a_marked_test_that_skips_fails(suite, monkeypatch) -> None:
    monkeypatch.setenv(CI_ENV, "1")
    result = suite.runpytest()
    # skipped at setup, so an error; skipped in the call, a failure; an unmarked skip stays
    result.assert_outcomes(passed=1, errors=1, failed=1, skipped=1)
    result.stdout.fnmatch_lines(
        [
            f"Skipped: needs the absent one (apt-get install it) -- {CI_ENV}=1: a test "
            "marked requires('absent') may not skip",
            f"Skipped: the test's own reason -- {CI_ENV}=1: a test marked "
            "requires('present') may not skip",
        ],
        consecutive=False,
    )
    assert result.ret == pytest.ExitCode.TESTS_FAILED


def test_the_flag_is_1_only(suite, monkeypatch) -> None:
    monkeypatch.setenv(CI_ENV, "0")
    suite.runpytest().assert_outcomes(passed=1, skipped=3)


@pytest.mark.parametrize("args", ['"nonesuch"', "", '"present", "nonesuch"'])
def test_an_unknown_or_missing_name_stops_the_run(pytester, args) -> None:
    pytester.makeconftest(CONFTEST)
    pytester.makeini(INI)
    pytester.makepyfile(f"import pytest\n@pytest.mark.requires({args})\ndef test_x(): pass\n")
    result = pytester.runpytest()
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*test_x: @pytest.mark.requires*: name one or more of *"])


def test_every_requirement_can_be_looked_for_and_says_how_to_install_it() -> None:
    for name, req in REQUIREMENTS.items():
        assert isinstance(req.found(), bool), name
        assert "install" in req.what, name


def test_ci_installs_every_debian_package_a_requirement_names() -> None:
    """.ci/run's `debian_packages=(...)` line is the Debian packages of REQUIREMENTS, no
    fewer (a test would fail in CI) and no more (an install nothing uses)."""
    ci = (ROOT / ".ci" / "run").read_text()
    (line,) = re.findall(r"(?m)^debian_packages=\((.*)\)$", ci)
    assert set(shlex.split(line)) == {r.debian for r in REQUIREMENTS.values() if r.debian}
    assert re.search(rf"(?m)^export {CI_ENV}=1$", ci), f".ci/run does not export {CI_ENV}=1"
