"""Where a fit and its exports go: inside a session (SESSION/fit, SESSION/export), else beside the stack."""
from __future__ import annotations

from pathlib import Path


def is_session(folder: Path) -> bool:
    return (Path(folder) / "journal.jsonl").exists()


def default_out(src: Path) -> Path:
    """A session's fit goes inside it (SESSION/fit); any other stack's into ./fit-NAME."""
    src = Path(src)
    return src / "fit" if is_session(src) else Path(f"fit-{src.resolve().name}")


def export_folder(fit: Path) -> Path:
    """Where a fit's exports go: SESSION/export beside a session's fit (as domed does), else FIT/export."""
    fit = Path(fit)
    return fit.parent / "export" if is_session(fit.parent) else fit / "export"
