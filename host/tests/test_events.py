"""The events table (host/dome/events.toml) is the one definition: the doc is generated from it, publishers are
checked against it, and every event name the code emits or matches is declared there."""
import re
from pathlib import Path

import pytest

from dome import events

ROOT = Path(__file__).resolve().parents[2]


def test_the_api_doc_s_event_table_is_the_generated_one():
    assert events.main(["--check", str(ROOT / "docs" / "api.md")]) == 0


def test_an_undeclared_event_or_field_is_refused():
    events.check({"ev": "frame_verified", "session": "s", "lamp": 3, "ok": True, "done": 1, "total": 64})
    with pytest.raises(events.UndeclaredEvent, match="'frame_exploded' is not declared"):
        events.check({"ev": "frame_exploded"})
    with pytest.raises(events.UndeclaredEvent, match=r"fields \['colour'\] are not declared"):
        events.check({"ev": "retry", "lamp": 3, "colour": "red"})


def test_every_event_name_in_the_code_is_declared():
    patterns = [r'emit\("(\w+)"', r'"ev": "(\w+)"', r'ev="(\w+)"', r'ev\["ev"\] == "(\w+)"',
                r'ev\.get\("ev"\) == "(\w+)"', r'e\["ev"\] == "(\w+)"']
    found = set()
    for path in (ROOT / "host" / "dome").rglob("*.py"):
        if {"sim", "camera"} & set(path.relative_to(ROOT / "host" / "dome").parts[:-1]):
            continue          # (the simulator's trace has events of its own: hw-sim/README.md)
        text = path.read_text()
        for p in patterns:
            found |= {(m, path.name) for m in re.findall(p, text)}
    assert len(found) > 20
    journal = {"frame", "check_shot", "state", "stored", "created", "sequence", "calibration"}   # journal lines
    undeclared = sorted((name, f) for name, f in found if name not in events.EVENTS and name not in journal)
    assert undeclared == []
