"""Fitting many sessions across machines with Dask distributed: one task per stack, each fitted where it runs
(its numba kernels use that machine's cores), results gathered as small summaries.

    from dask.distributed import Client
    client = Client("tcp://scheduler:8786")          # or LocalCluster() on one machine
    fit_many(client, ["/data/sessions/a", "/data/sessions/b"], out_root="/data/fits")

The stacks and out_root must be on storage every worker sees (NFS, a shared disk)."""
from __future__ import annotations

import socket
from pathlib import Path

from .params import FitParams


def fit_one(source: str, out: str, params: dict | None = None, report: bool = True) -> dict:
    """Fit one stack (runs on a worker); returns a JSON-able summary, or the error for that stack."""
    from .pipeline import fit_stack
    from .report import write_report

    try:
        res = fit_stack(source, out, FitParams.from_dict(params or {}), workers_note=socket.gethostname())
        if report:
            write_report(out)
        return {"source": source, "out": out, "ok": True, "seconds": round(res.seconds, 3),
                "megapixels": res.megapixels, "worker": socket.gethostname(), "stats": res.stats}
    except Exception as exc:       # one bad stack must not sink the batch: report it with the others
        return {"source": source, "out": out, "ok": False, "error": f"{type(exc).__name__}: {exc}",
                "worker": socket.gethostname()}


def fit_many(client, sources: list[str], out_root: str, params: dict | None = None, report: bool = True,
             progress=None) -> list[dict]:
    """Submit every stack to the Dask cluster behind `client` and gather the summaries (input order)."""
    from dask.distributed import as_completed

    futures = {}
    for src in sources:
        out = str(Path(out_root) / Path(src).resolve().name)
        futures[client.submit(fit_one, str(src), out, params, report, pure=False)] = src
    results = {}
    for i, fut in enumerate(as_completed(futures), 1):
        results[futures[fut]] = fut.result()
        if progress:
            progress(i, len(futures))
    return [results[s] for s in sources]
