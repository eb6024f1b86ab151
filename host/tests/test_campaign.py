"""Which sessions a campaign fit takes from a sessions folder (fit/campaign.py)."""
import datetime as dt

import pytest

from dome.atomic import atomic_write_json
from dome.fit.campaign import choose, parse_date
from dome.session import Session


def _session(root, name, created, state="done", settings=None, stack=True):
    s = Session.create(root, object_name=name, lamps=[0], light_dirs={0: [0.0, 0.0, 1.0]}, sid=name,
                       settings=settings)
    s.manifest.update(created=created, state=state)
    atomic_write_json(s.root / "session.json", s.manifest)
    if stack:
        (s.root / "stack.json").write_text("{}")
    return s.root


def test_completed_object_sessions_since_the_date_are_taken_the_rest_named(tmp_path):
    new = _session(tmp_path, "a-new", "2026-12-20T10:00:00+0000")
    old = _session(tmp_path, "b-old", "2026-11-30T23:59:59+0000")
    aborted = _session(tmp_path, "c-aborted", "2026-12-21T10:00:00+0000", state="aborted")
    check = _session(tmp_path, "d-check", "2026-12-21T10:00:00+0000", settings={"exposure_check": True})
    cal = _session(tmp_path, "e-cal", "2026-12-21T10:00:00+0000", settings={"calibration_run": {"kind": "spheres"}})
    unfinished = _session(tmp_path, "f-nostack", "2026-12-22T10:00:00+0000", stack=False)
    (tmp_path / "not-a-session").mkdir()
    got = {c.folder: c for c in choose(tmp_path, parse_date("2026-12-01"))}
    assert [f for f, c in got.items() if c.taken] == [new]
    assert "before 2026-12-01" in got[old].reason
    assert "not completed (aborted" in got[aborted].reason
    assert "exposure check" in got[check].reason and "calibration" in got[cal].reason
    assert "no stack.json" in got[unfinished].reason
    assert {c.folder for c in choose(tmp_path) if c.taken} == {new, old}      # (no date: every completed one)


def test_a_bad_date_or_folder_is_refused_plainly(tmp_path):
    with pytest.raises(ValueError, match="YYYY-MM-DD"):
        parse_date("last tuesday")
    assert parse_date("2026-12-01T08:00:00") == dt.date(2026, 12, 1)
    with pytest.raises(ValueError, match="not a folder"):
        choose(tmp_path / "nowhere")
