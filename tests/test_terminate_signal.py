"""SIGTERM stops a command wherever it lands (`gcs.errors.raise_terminated`): also inside
llvmlite's ctypes callbacks, where numba reads and writes its compiled-code cache and a raised
exception would be printed, dropped, and the process would fly on."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

# A child that takes SIGTERM while it runs code that llvmlite's callbacks run in (a frame
# whose file is under llvmlite's folder, as `_raw_object_cache_notify`'s is)
_IN_CALLBACK = textwrap.dedent(
    """
    import inspect, os, signal, sys, time
    import llvmlite
    from gcs.errors import Terminated, raise_terminated

    signal.signal(signal.SIGTERM, raise_terminated)
    code = '''
    def callback():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.2)  # the handler ran in here: it must not raise
        print("callback finished", flush=True)
    '''
    where = os.path.join(os.path.dirname(llvmlite.__file__), "callback_under_test.py")
    scope = {"os": os, "signal": signal, "time": time}
    exec(compile(code, where, "exec"), scope)
    try:
        scope["callback"]()
        time.sleep(5)  # the signal again, outside: Terminated here
        print("never stopped", flush=True)
    except Terminated:
        sys.exit(143)
    """
)

# A child that compiles numba functions until SIGTERM stops it (most of its time in numba,
# some in the cache callbacks)
_COMPILING = textwrap.dedent(
    """
    import signal, sys
    import numba
    from gcs.errors import Terminated, raise_terminated

    signal.signal(signal.SIGTERM, raise_terminated)
    print("ready", flush=True)
    try:
        for i in range(10_000):
            scope = {}
            exec(f"def f(x):\\n    return x * {i} + 1\\n", scope)
            numba.njit(scope["f"])(1.0)
    except Terminated:
        sys.exit(143)
    """
)


def test_sigterm_inside_an_llvmlite_callback_is_taken_once_it_returns():
    r = subprocess.run(
        [sys.executable, "-c", _IN_CALLBACK], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 143, (r.stdout, r.stderr)
    assert r.stdout.splitlines() == ["callback finished"], r.stdout
    assert r.stderr == ""


@pytest.mark.parametrize("delay_s", [0.3, 0.7, 1.1])
def test_sigterm_while_numba_compiles_stops_the_process_cleanly(delay_s):
    p = subprocess.Popen(
        [sys.executable, "-c", _COMPILING],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert p.stdout.readline() == "ready\n"
        try:
            p.communicate(timeout=delay_s)
        except subprocess.TimeoutExpired:
            pass
        p.terminate()
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 143, err
    assert "Exception ignored" not in err and "Traceback" not in err, err
