"""What follows every fit, wherever it runs (dome fit, the daemon, a cluster worker): the lamp check, then the
report and the web viewer's pyramid."""
from __future__ import annotations

from pathlib import Path


def finish(fit_dir: Path, report: bool = True, check_lamps: bool = True):
    """FIT/lampcheck.json (check_lamps), FIT/index.html and FIT/viewer/ (report); returns the lamp check's
    lampcheck.Findings."""
    from .lampcheck import Findings, check_and_write

    fit_dir = Path(fit_dir)
    moved = check_and_write(fit_dir) if check_lamps else Findings()
    if report:
        from .pyramid import build as build_pyramid
        from .report import write_report
        write_report(fit_dir)
        build_pyramid(fit_dir)          # (the console's viewer opens a large fit at once from it)
    return moved
