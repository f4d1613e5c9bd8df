"""Running a campaign: its tasks on local worker processes or a Dask cluster, each result
written once, as it finishes, to one CSV file.

- **Resumable:** the CSV names each row's task (`Task.key`); a rerun of the same SPEC reads
  the file and runs only the tasks missing from it.
- **Exactly once:** only this process writes rows, one per finished task. A local worker that
  dies (killed, out of memory) breaks the pool: the tasks it and the others had in flight
  are submitted again to a new pool, and a task whose worker died `MAX_ATTEMPTS` times is
  reported and stopped on. On a Dask cluster the scheduler reruns a dead worker's tasks
  elsewhere (its `allowed-failures`); its result still reaches this process once.
- **Visible:** `progress(done, total, failed, eta_s)` after every row.
"""

from __future__ import annotations

import collections
import csv
import hashlib
import multiprocessing
import os
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from gcs.errors import MqsError
from gcs.sweep.spec import Campaign, Task
from gcs.sweep.tasks import RESULT_FIELDS, run_task
from gcs.threads import one_blas_thread

MAX_ATTEMPTS = 3  # a task whose worker died this many times is not tried again


class SweepError(MqsError):
    """A campaign could not go on (its results file, a task that kills its workers)."""


@dataclass
class SweepReport:
    total: int
    skipped: int  # done already (in the results file)
    ran: int
    failed: int  # rows with an `error` (a task that could not be planned or flown)
    restarts: int  # local worker pools rebuilt after a worker died
    wall_s: float
    out_path: str

    def to_dict(self) -> dict:
        return dict(vars(self))


class ResultStore:
    """The campaign's CSV: a header, then one row per finished task, flushed as written; beside
    it, `<FILE>.campaign` names the campaign (a digest of its scenario, seeds and grid), so
    that a rerun resumes only its own campaign's rows."""

    def __init__(self, path: Path, campaign: Campaign) -> None:
        self.path = path
        self.fields = ["task", *(k for k, _ in campaign.grid), *RESULT_FIELDS]
        self.done: set[str] = set()
        tag = path.with_name(path.name + ".campaign")
        digest = campaign.digest()
        try:
            if path.exists() and path.stat().st_size:
                self._check_same(path, tag, digest)
                self._cut_partial_row(path)
                with path.open(newline="", encoding="utf-8") as fh:
                    self.done = {row["task"] for row in csv.DictReader(fh)}
                self._fh = path.open("a", newline="", encoding="utf-8")
                self._csv = csv.DictWriter(self._fh, self.fields)
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                tag.write_text(f"{digest}\n{campaign.source}\n", encoding="utf-8")
                self._fh = path.open("w", newline="", encoding="utf-8")
                self._csv = csv.DictWriter(self._fh, self.fields)
                self._csv.writeheader()
                self._fh.flush()
        except OSError as exc:
            raise SweepError(f"{path}: cannot write the results there: {exc.strerror}") from None

    def _check_same(self, path: Path, tag: Path, digest: str) -> None:
        with path.open(newline="", encoding="utf-8") as fh:
            header = next(csv.reader(fh), [])
        theirs = tag.read_text(encoding="utf-8").split("\n", 1)[0] if tag.exists() else None
        if header != self.fields or theirs != digest:
            raise SweepError(
                f"{path}: holds another campaign's results (other columns, scenario, seeds or "
                "grid); give another --out, or remove it to start again"
            )

    @staticmethod
    def _cut_partial_row(path: Path) -> None:
        """A run killed while writing a row leaves part of it: cut back to the last newline."""
        data = path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            with path.open("r+b") as fh:
                fh.truncate(end)

    def write(self, row: dict) -> None:
        if row["task"] in self.done:  # never twice, whatever a scheduler did
            return
        self._csv.writerow({k: row.get(k, "") for k in self.fields})
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.done.add(row["task"])

    def close(self) -> None:
        self._fh.close()


def run_campaign(
    campaign: Campaign,
    out_path: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int, int, float | None], None] | None = None,
) -> SweepReport:
    """Run every task of ``campaign`` not yet in ``out_path``: on ``workers`` local processes
    (default: the machine's cores), or on the Dask cluster at ``scheduler`` (an address, e.g.
    tcp://10.0.0.5:8786)."""
    wall0 = time.perf_counter()
    tasks = campaign.tasks()
    store = ResultStore(Path(out_path), campaign)
    todo = [t for t in tasks if t.key not in store.done]
    state = {"ran": 0, "failed": 0, "restarts": 0}

    def finished(row: dict) -> None:
        store.write(row)
        state["ran"] += 1
        state["failed"] += bool(row.get("error"))
        if progress is not None:
            elapsed = time.perf_counter() - wall0
            left = len(todo) - state["ran"]
            eta = elapsed / state["ran"] * left if state["ran"] else None
            progress(len(tasks) - left, len(tasks), state["failed"], eta)

    try:
        if scheduler is not None:
            _on_dask(campaign, todo, scheduler, finished)
        else:
            state["restarts"] = _on_local(campaign, todo, workers or os.cpu_count() or 1, finished)
    finally:
        store.close()
    return SweepReport(
        total=len(tasks),
        skipped=len(tasks) - len(todo),
        ran=state["ran"],
        failed=state["failed"],
        restarts=state["restarts"],
        wall_s=time.perf_counter() - wall0,
        out_path=str(out_path),
    )


def _on_local(
    campaign: Campaign, todo: list[Task], workers: int, finished: Callable[[dict], None]
) -> int:
    """Local worker processes (fresh interpreters: no copy of this one's state), at most
    `workers` tasks in flight, so that a pool broken by a dying worker names the tasks it
    may have cost; the number of pools rebuilt."""
    queue = collections.deque(todo)
    attempts: collections.Counter[str] = collections.Counter()
    restarts = 0
    one_blas_thread()  # the workers inherit it (gcs/threads.py: twice as fast on 2 cores)
    ctx = multiprocessing.get_context("spawn")
    while queue:
        pool = ProcessPoolExecutor(max_workers=min(workers, len(queue)), mp_context=ctx)
        in_flight: dict = {}
        broken: list[Task] = []
        try:
            while queue or in_flight:
                while queue and len(in_flight) < workers and not broken:
                    task = queue.popleft()
                    attempts[task.key] += 1
                    in_flight[pool.submit(run_task, campaign, task)] = task
                if not in_flight:
                    break
                done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                for fut in done:
                    task = in_flight.pop(fut)
                    try:
                        row = fut.result()
                    except BrokenProcessPool:
                        broken.append(task)
                        continue
                    except Exception as exc:  # a bug, not a refusal (those are rows)
                        raise SweepError(
                            f"task {task.key} failed with {type(exc).__name__}: {exc}; the "
                            "results so far are kept, a rerun resumes after them"
                        ) from exc
                    finished(row)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)  # the queued tasks are not run
            raise
        pool.shutdown(wait=True)
        if broken:
            restarts += 1
            worst = max(broken, key=lambda t: attempts[t.key])
            if attempts[worst.key] >= MAX_ATTEMPTS:
                raise SweepError(
                    f"task {worst.key}: its worker died in each of {attempts[worst.key]} tries "
                    "(killed, or out of memory); stopping. The results so far are kept"
                )
            queue.extendleft(reversed(broken))  # they go first on the new pool
    return restarts


def _dask_key(campaign: Campaign, task: Task) -> str:
    """The task's name on the cluster: the same task of the same campaign, the same name."""
    digest = hashlib.sha256(f"{campaign.source}\n{campaign.grid}\n{task.key}".encode())
    return f"mqs-sweep-{digest.hexdigest()[:24]}"


def _on_dask(
    campaign: Campaign, todo: list[Task], scheduler: str, finished: Callable[[dict], None]
) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise SweepError(
            "--scheduler needs Dask's distributed scheduler: pip install 'mqs[cluster]'"
        ) from None
    try:
        client = Client(scheduler, timeout="30s")
    except OSError as exc:
        raise SweepError(
            f"--scheduler {scheduler}: cannot reach the Dask scheduler: {exc}"
        ) from None
    with client:
        # one future per task; the driver alone writes rows, so a task rerun after its
        # worker died is still written once
        shared = client.scatter(campaign, broadcast=True)  # sent once, not with every task
        futures = [client.submit(run_task, shared, t, key=_dask_key(campaign, t)) for t in todo]
        for fut in as_completed(futures):
            try:
                row = fut.result()
            except Exception as exc:
                raise SweepError(
                    f"a task failed on the cluster with {type(exc).__name__}: {exc}; the results "
                    "so far are kept, a rerun resumes after them"
                ) from exc
            finished(row)
