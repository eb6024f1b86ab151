"""Which sessions of a sessions folder a campaign fit takes (`dome fit --sessions-dir DIR --since DATE`): the
completed object captures created on or after the date; the others passed over, each with its reason."""
from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

from ..session import Session


@dataclass(frozen=True)
class Choice:
    folder: Path
    taken: bool
    reason: str = ""          # why it is passed over


def parse_date(text: str) -> dt.date:
    """YYYY-MM-DD (or a full ISO time, whose date is taken)."""
    try:
        return dt.datetime.fromisoformat(text).date()
    except ValueError:
        raise ValueError(f"--since {text!r}: a date as YYYY-MM-DD") from None


def _created(manifest: dict) -> dt.date | None:
    try:
        return dt.datetime.strptime(manifest.get("created", ""), "%Y-%m-%dT%H:%M:%S%z").date()
    except ValueError:
        return None


def choose(sessions_dir: Path, since: dt.date | None = None) -> list[Choice]:
    """Every session folder in `sessions_dir` (name order) and whether the campaign fits it."""
    sessions_dir = Path(sessions_dir)
    if not sessions_dir.is_dir():
        raise ValueError(f"--sessions-dir {sessions_dir}: not a folder")
    out = []
    for s in Session.every(sessions_dir):
        settings = s.manifest.get("settings") or {}
        created = _created(s.manifest)
        if since is not None and (created is None or created < since):
            reason = f"created {created or 'at an unknown date'}, before {since}"
        elif settings.get("exposure_check"):
            reason = "an exposure check, not an object"
        elif settings.get("calibration_run"):
            reason = "a calibration capture (dome calibrate solves it)"
        elif s.state != "done":
            reason = f"not completed ({s.state}{': ' + s.manifest['reason'] if s.manifest.get('reason') else ''})"
        elif not (s.root / "stack.json").exists():
            reason = "no stack.json (its capture did not finish)"
        else:
            reason = ""
        out.append(Choice(s.root, taken=not reason, reason=reason))
    return out
