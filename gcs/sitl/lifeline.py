"""A child's lifeline to the launcher that started it: no orphan, ever, whatever kills the launcher.

The launcher makes one pipe per run (:class:`Lifeline`) and keeps its write end to itself; each
child gets the read end (inherited, named by ``$MQS_LIFELINE_FD``) and calls
:func:`watch_from_env` at its entry point. A daemon thread blocks on ``os.read(fd, 1)``; the
launcher never writes, so the read returns only when the last write end closes: when the
launcher exits, however it exits (SIGKILL included, since the kernel closes its fds). Then the
child

1. removes the run's temporary files named in ``$MQS_LIFELINE_REMOVE`` (the launcher cannot
   any more: whichever child sees the end first removes them, the others find them gone),
2. stops itself by its normal path, a SIGTERM to itself (its handlers close logs and sockets),
3. and, if it is still alive ``grace_s`` later, ends with ``os._exit(EXIT_ORPHANED)``.

:func:`watch_silence` is the same end for a process started by hand, with no launcher: it
stops once its peer has been silent for too long (``mqs vehicle --exit-after``).
Pure Python: no ``prctl``, no C calls.
"""

from __future__ import annotations

import os
import shutil
import signal
import stat
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, MutableMapping
from pathlib import Path

FD_ENV_VAR = "MQS_LIFELINE_FD"
REMOVE_ENV_VAR = "MQS_LIFELINE_REMOVE"
GRACE_S = 2.0  # after its own SIGTERM, how long a child has to stop before os._exit
EXIT_ORPHANED = 128 + signal.SIGTERM  # a child that had to be ended: as if killed by SIGTERM
_REMOVABLE_PREFIX = "mqs-"  # the launcher's temporary folder and truth board, nothing else


class Lifeline:
    """The launcher's side: a pipe whose write end only this process holds (it is not
    inheritable, and a forked child closes it with :meth:`close_in_fork`). ``remove``: the
    run's temporary paths (names starting ``mqs-``) a child deletes if the launcher vanishes
    without removing them. ``close()`` when every child is gone; a context manager."""

    def __init__(self, remove: Iterable[Path] = ()) -> None:
        self.remove = tuple(Path(p) for p in remove)
        self.read_fd, self._write_fd = os.pipe()  # both close-on-exec

    def child_env(self, env: Mapping[str, str]) -> dict[str, str]:
        """``env`` plus the variables that tie a child to this lifeline."""
        out = dict(env)
        out[FD_ENV_VAR] = str(self.read_fd)
        paths = [str(p) for p in self.remove]
        if paths:
            out[REMOVE_ENV_VAR] = os.pathsep.join(paths)
        else:
            out.pop(REMOVE_ENV_VAR, None)
        return out

    def close_in_fork(self) -> None:
        """In a child forked from the launcher: drop the inherited write end (else the child
        would hold its own lifeline open)."""
        os.close(self._write_fd)

    def close(self) -> None:
        for fd in (self._write_fd, self.read_fd):
            try:
                os.close(fd)
            except OSError:
                pass
        self._write_fd = self.read_fd = -1

    def __enter__(self) -> Lifeline:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def watch_from_env(environ: MutableMapping[str, str] | None = None) -> threading.Thread | None:
    """At a child's entry point: watch the lifeline named by ``$MQS_LIFELINE_FD``, if any (the
    variables are removed from the environment, so that a grandchild does not take an fd
    number of ours for its own). None when not started by a launcher."""
    env = os.environ if environ is None else environ
    text = env.pop(FD_ENV_VAR, None)
    remove = [Path(p) for p in env.pop(REMOVE_ENV_VAR, "").split(os.pathsep) if p]
    if text is None:
        return None
    try:
        fd = int(text)
        if not stat.S_ISFIFO(os.fstat(fd).st_mode):
            raise OSError(f"fd {fd} is not a pipe")
    except (ValueError, OSError) as exc:
        print(f"mqs: ignoring ${FD_ENV_VAR}={text!r}: {exc}", file=sys.stderr, flush=True)
        return None
    return watch(fd, remove=remove)


def watch(fd: int, *, remove: Iterable[Path] = (), grace_s: float = GRACE_S) -> threading.Thread:
    """Start the daemon thread that ends this process when the pipe ``fd`` reaches its end."""

    def run() -> None:
        _block_stop_signals()
        while True:
            try:
                if os.read(fd, 1) == b"":
                    break
            except InterruptedError:
                continue
            except OSError:
                break  # the fd is gone: treat it as the launcher's end
        remove_paths(remove)
        end_process(grace_s)

    t = threading.Thread(target=run, name="mqs-lifeline", daemon=True)
    t.start()
    return t


def watch_silence(
    last_heard_s: Callable[[], float],
    limit_s: float,
    say: Callable[[str], None],
    *,
    grace_s: float = GRACE_S,
    poll_s: float = 1.0,
) -> threading.Thread:
    """Start a daemon thread that ends this process once ``time.monotonic() - last_heard_s()``
    exceeds ``limit_s`` seconds: it says so with ``say`` (one line), then stops as
    :func:`watch` does."""

    def run() -> None:
        _block_stop_signals()
        while True:
            silent_s = time.monotonic() - last_heard_s()
            if silent_s > limit_s:
                break
            time.sleep(min(poll_s, max(0.01, limit_s - silent_s)))
        say(f"nothing from the fusion center for {limit_s:g} s (--exit-after), exiting")
        end_process(grace_s)

    t = threading.Thread(target=run, name="mqs-exit-after", daemon=True)
    t.start()
    return t


def end_process(grace_s: float = GRACE_S) -> None:
    """From a watcher thread: SIGTERM this process (its normal stop), then, should it still be
    alive after ``grace_s``, end it without further ado."""
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(grace_s)
    try:
        sys.stderr.flush()
    finally:
        os._exit(EXIT_ORPHANED)


def remove_paths(paths: Iterable[Path]) -> None:
    """Remove the run's temporary files and folders (names starting ``mqs-`` only: a stray
    environment variable must not delete anything else); missing ones are fine."""
    for p in paths:
        if not p.name.startswith(_REMOVABLE_PREFIX):
            continue
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        except OSError:
            pass


def _block_stop_signals() -> None:
    """A watcher thread leaves SIGTERM and SIGINT to the main thread, whose handlers they are."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
