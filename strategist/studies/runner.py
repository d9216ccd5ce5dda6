"""The Dask runner: a study's cases on a LocalCluster or an existing cluster, results as they come.

As many cases are in flight as the cluster has threads (each worker gets one at a time,
so a worker that dies takes only its own case with it); a case whose worker dies is
tried again on another worker (``allowed_failures`` times on a LocalCluster; an existing
cluster: its scheduler's ``distributed.scheduler.allowed-failures``), then recorded as
failed, and the study goes on.
"""

from __future__ import annotations

import logging
import os
import sys
import time
import uuid
from collections import Counter, deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from strategist.errors import InputError

from .cases import RaceFn, run_case
from .results import FAILED, SUMMARY_FILE, ResultsStore, plot_summary
from .study import Case, Study

__all__ = ["run_study", "StudyReport", "execute_case", "default_workers"]

CaseFn = Callable[..., dict[str, Any]]
"""``case_fn(case, data, race_fn) -> results columns``: what a worker runs per case
(:func:`strategist.studies.cases.run_case`; tests pass their own)."""


@dataclass
class StudyReport:
    """What a run of a study did (the CLI's ``--json``)."""

    cases: int
    ok: int
    """Cases with a result (any plan status, finished or not)."""
    failed: int
    """Cases with no result: an error, or their worker died (``status = "failed"``)."""
    skipped: int
    """Cases already in DIR/results.parquet (a resumed study)."""
    ran: int
    wall_s: float
    workers: int
    scheduler: str | None
    statuses: dict[str, int] = field(default_factory=dict)
    input_builds: int = 0
    """Inputs (route, forecast, ...) the workers built this run: at most one per worker and input."""
    results: str = ""
    summary: str | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def execute_case(case: Case, data: dict[str, bytes] | None, case_fn: CaseFn, race_fn: RaceFn | None) -> dict[str, Any]:
    """Run one case where it lands (a worker) and say how it went: a case's own error is
    its result (status failed, the message), never the study's."""
    from . import cases

    t0 = time.perf_counter()
    builds = sum(cases.BUILDS.values())
    try:
        outcome = dict(case_fn(case, data, race_fn))
    except Exception as exc:  # noqa: BLE001 - the study goes on
        outcome = {"status": FAILED, "message": f"{type(exc).__name__}: {exc}"}
    outcome["wall_s"] = time.perf_counter() - t0
    outcome["worker"] = _worker_name()
    outcome["_input_builds"] = sum(cases.BUILDS.values()) - builds
    return outcome


def _worker_name() -> str:
    try:
        from distributed import get_worker

        w = get_worker()
        return str(w.name if w.name is not None and not str(w.name).startswith("tcp") else w.address)
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"


class _Cluster:
    """A Dask client on a new LocalCluster or an existing scheduler."""

    def __init__(self, workers: int | None, scheduler: str | None, allowed_failures: int):
        import dask
        from distributed import Client, LocalCluster

        self.cluster = None
        self.address = scheduler
        if scheduler:
            try:
                self.client = Client(scheduler, timeout="15s")
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot reach a Dask scheduler at {scheduler} ({type(exc).__name__}: {exc})",
                                 field="--scheduler") from None
            try:
                self.client.wait_for_workers(1, timeout=60)
            except TimeoutError:
                self.client.close()
                raise InputError(f"the scheduler at {scheduler} has no workers (start some with "
                                 f"`dask worker {scheduler}`)", field="--scheduler") from None
        else:
            n = workers or default_workers()
            with dask.config.set({"distributed.scheduler.allowed-failures": allowed_failures,
                                  "distributed.worker.daemon": False}):
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                            dashboard_address=None, silence_logs=logging.CRITICAL)
            self.client = Client(self.cluster)
            self.client.wait_for_workers(n, timeout=120)
            self.address = None

    def threads(self) -> int:
        return sum(self.client.nthreads().values())

    def workers(self) -> int:
        return len(self.client.nthreads())

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


def run_study(study: Study, out: str | Path, *, workers: int | None = None, scheduler: str | None = None,
              retry_failed: bool = False, progress: bool = True, case_fn: CaseFn = run_case,
              race_fn: RaceFn | None = None, allowed_failures: int = 1, flush_every: int = 4,
              plot: bool = True) -> StudyReport:
    """Run the cases of ``study`` not yet in ``out``/results.parquet on Dask and write the
    results and the summary plot there.

    ``workers``: a LocalCluster of that many single-threaded worker processes (default one
    per core); ``scheduler``: the address of an existing cluster instead (its workers need
    the strategist installed, nothing else: input files travel with the cases).
    ``race_fn``: the closed loop for race mode (see :data:`strategist.studies.cases.RaceFn`)."""
    t0 = time.perf_counter()
    out = Path(out)
    if workers is not None and scheduler is not None:
        raise InputError("give --workers or --scheduler, not both")
    if workers is not None and workers < 1:
        raise InputError(f"must be at least 1, got {workers}", field="--workers")
    if study.mode == "race" and race_fn is None and case_fn is run_case:
        raise InputError("race mode needs the closed-loop simulator: run it with `strategist sweep`")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output directory ({exc.strerror or exc})", field="--out") from None
    store = ResultsStore(out, study, flush_every=flush_every)
    done = store.done(retry_failed)
    pending = deque(c for c in study.cases if c.case_id not in done)
    skipped = len(study.cases) - len(pending)
    ran = builds = n_workers = 0
    address = None
    if pending:
        from tqdm import tqdm

        cluster = _Cluster(workers, scheduler, allowed_failures)
        address = cluster.address or "LocalCluster"
        n_workers = cluster.workers()
        bar = tqdm(total=len(study.cases), initial=skipped, unit="case", desc="sweep", file=sys.stderr,
                   disable=not progress, dynamic_ncols=True, smoothing=0.1)
        try:
            ran, builds = _run_pending(cluster, study, pending, store, bar, case_fn, race_fn)
        finally:
            bar.close()
            store.save()
            cluster.close()
    else:
        store.save()
    rows = store.ordered()
    summary = None
    if plot and rows:
        summary = str(plot_summary(rows, study.keys, out / SUMMARY_FILE, title=study.path.name, mode=study.mode))
    statuses: Counter[Any] = Counter(r.get("status") for r in rows)
    failed = statuses.get(FAILED, 0)
    return StudyReport(cases=len(study.cases), ok=len(rows) - failed, failed=failed, skipped=skipped, ran=ran,
                       wall_s=time.perf_counter() - t0, workers=n_workers, scheduler=address,
                       statuses=dict(statuses), input_builds=builds, results=str(store.path), summary=summary)


def _run_pending(cluster: _Cluster, study: Study, pending: deque, store: ResultsStore, bar, case_fn, race_fn):
    from distributed import as_completed

    client = cluster.client
    shipped: dict[str, Any] = {}  # sha256 -> the file's bytes, scattered once to the cluster

    def data_of(case: Case) -> dict[str, Any]:
        out = {}
        for name, ref in case.files.items():
            if ref.sha256 not in shipped:
                shipped[ref.sha256] = client.scatter(study.files[ref.sha256].read_bytes(), hash=False)
            out[name] = shipped[ref.sha256]
        return out

    run = uuid.uuid4().hex[:8]
    in_flight: dict[Any, Case] = {}  # a future's key -> its case
    futures = as_completed()

    def top_up() -> None:
        cap = max(1, cluster.threads())
        while pending and len(in_flight) < cap:
            case = pending.popleft()
            fut = client.submit(execute_case, case, data_of(case), case_fn, race_fn, key=f"case-{case.case_id}-{run}",
                                pure=False)
            in_flight[fut.key] = case
            futures.add(fut)

    top_up()
    ran = builds = 0
    for fut in futures:
        case = in_flight.pop(fut.key)
        try:
            outcome = fut.result()
        except Exception as exc:  # noqa: BLE001 - the worker died, or the task could not run
            outcome = {"status": FAILED, "message": _why(exc)}
            last = getattr(getattr(exc, "last_worker", None), "address", None)
            outcome["worker"] = last
        fut.release()
        builds += int(outcome.pop("_input_builds", 0) or 0)
        store.add(case, outcome)
        ran += 1
        bar.update(1)
        if outcome.get("status") == FAILED:
            bar.set_postfix_str(f"{sum(r.get('status') == FAILED for r in store.rows.values())} failed")
        top_up()
    return ran, builds


def _why(exc: BaseException) -> str:
    from distributed.scheduler import KilledWorker

    if isinstance(exc, KilledWorker):
        return (f"its worker died while running it, {exc.allowed_failures + 1} times (killed, out of memory or "
                f"crashed; the last was {getattr(exc.last_worker, 'address', '?')})")
    return f"{type(exc).__name__}: {exc}"
