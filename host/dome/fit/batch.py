"""Fitting many stacks on a Dask distributed cluster: one task per stack, each fitted where it runs (its numba
kernels use that machine's cores), results gathered as small summaries (FitOutcome).

    client = connect("tcp://scheduler:8786")              # or Client(LocalCluster()) on one machine
    fit_many(client, [FitTask("/data/sessions/a", "/data/sessions/a/fit"), ...])

The stacks and outputs must be on storage every worker sees (NFS, a shared disk), under the same paths. A worker
lost mid-fit (killed, its machine down) has its task run again on another: the scheduler retries a task up to
`distributed.scheduler.allowed-failures` times (3) before giving it up, which fit_many reports as that stack's
failure. One bad stack never sinks the batch."""
from __future__ import annotations

import os
import socket
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .params import FitParams


class ClusterError(Exception):
    """The Dask scheduler cannot be reached or used."""


@dataclass(frozen=True)
class FitTask:
    source: str            # a stack, session or .lp folder, as every worker sees it
    out: str               # its fit folder
    params: tuple = ()     # this task's fit parameters over the batch's, as (name, value) pairs


@dataclass
class FitOutcome:
    source: str
    out: str
    ok: bool
    worker: str = ""       # the worker that fitted it (its Dask address; host:pid outside a cluster)
    seconds: float = 0.0
    megapixels: float = 0.0
    error: str = ""
    exports: dict = field(default_factory=dict)     # format -> its folder, or "skipped: why" / "failed: why"
    lamps_moved: list = field(default_factory=list)  # the lamp check's messages (fit/lampcheck.py)
    moved_lamps: list = field(default_factory=list)  # ... and the lamps it names
    stats: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def _worker_name() -> str:
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):            # (not inside a Dask worker)
        return f"{socket.gethostname()}:{os.getpid()}"


def fit_one(task: FitTask, params: dict | None = None, report: bool = True,
            exports: tuple[str, ...] = (), check_lamps: bool = True) -> FitOutcome:
    """Fit one stack (runs on a worker): maps, the lamp check, then (report) its report and viewer pyramid, then the
    exports named, each in EXPORT/FORMAT beside the fit (fit.folders.export_folder). Any error is the outcome's,
    not raised."""
    from .finish import finish
    from .pipeline import fit_stack

    worker = _worker_name()
    try:
        res = fit_stack(task.source, task.out, FitParams.from_dict(dict(params or {}, **dict(task.params))),
                        workers_note=worker)
        moved = finish(Path(task.out), report, check_lamps)
    except Exception as exc:       # one bad stack must not sink the batch: report it with the others
        return FitOutcome(task.source, task.out, ok=False, worker=worker, error=f"{type(exc).__name__}: {exc}")
    return FitOutcome(task.source, task.out, ok=True, worker=worker, seconds=round(res.seconds, 3),
                      megapixels=res.megapixels, stats=res.stats, exports=_export(Path(task.out), exports),
                      lamps_moved=moved.messages(), moved_lamps=moved.lamps)


def _export(fit: Path, names: tuple[str, ...]) -> dict:
    """The fit's exports; a format that fails is noted, the fit standing."""
    if not names:
        return {}
    from ..export.formats import export, plan
    from ..export.sources import ExportError, open_source
    from .folders import export_folder

    done = {}
    try:
        with plan(open_source(fit), list(names)) as src:
            for fmt in names:
                try:
                    done[fmt] = str(export(src, fmt, export_folder(fit) / fmt))
                except ExportError as exc:
                    done[fmt] = f"skipped: {exc}"
    except Exception as exc:
        done.update({fmt: f"failed: {exc}" for fmt in names if fmt not in done})
    return done


def connect(address: str, timeout_s: float = 10.0):
    """A Client of the Dask scheduler at `address` (tcp://HOST:PORT), or ClusterError saying what to do."""
    try:
        from distributed import Client
    except ImportError:
        raise ClusterError("dask.distributed is not installed (make setup installs it)") from None
    def unanswered(why) -> ClusterError:
        return ClusterError(f"no Dask scheduler answers at {address} ({why}); start one with `dask scheduler` and "
                            "workers with `dask worker ADDRESS` on machines that see the sessions")
    host, _, port = address.partition("://")[2].rpartition(":")
    if address.startswith("tcp://") and port.isdigit():
        try:                    # (a refused port is told at once; the Client would retry it until its timeout)
            socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
        except OSError as exc:
            raise unanswered(exc) from None
    try:
        return Client(address, timeout=timeout_s)
    except (OSError, TimeoutError, ValueError) as exc:
        raise unanswered(exc) from None


def fit_many(client, tasks: list[FitTask], params: dict | None = None, report: bool = True,
             exports: tuple[str, ...] = (), progress=None, check_lamps: bool = True) -> list[FitOutcome]:
    """Submit every task to the cluster behind `client` and gather the outcomes, in the tasks' order.
    progress(done, total) after each one."""
    from distributed import as_completed

    futures = {client.submit(fit_one, t, params, report, tuple(exports), check_lamps, pure=False, retries=0): t
               for t in tasks}
    results: dict[FitTask, FitOutcome] = {}
    for i, fut in enumerate(as_completed(futures), 1):
        task = futures[fut]
        try:
            results[task] = fut.result()
        except Exception as exc:       # the task itself never raises: a lost worker, too many retries, a cancel
            results[task] = FitOutcome(task.source, task.out, ok=False,
                                       error=f"the cluster gave it up: {type(exc).__name__}: {exc}")
        if progress:
            progress(i, len(futures))
    return [results[t] for t in tasks]
