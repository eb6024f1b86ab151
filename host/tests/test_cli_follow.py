"""dome capture's progress printer (console.follow) over an event stream as the daemon sends it."""
import io

from dome.console import follow as _follow


class Events:
    def __init__(self, events):
        self._events = events

    def events(self):
        yield from self._events


def test_a_warning_is_shown_with_its_reason_and_the_capture_goes_on():
    s = "20261221-coin"
    stream = [
        {"ev": "session_started", "job": 3, "session": s, "object": "coin", "lamps": 2, "remaining": 2},
        {"ev": "frame_verified", "session": s, "lamp": 0, "ok": True, "shift_px": None, "reason": "", "note": "",
         "done": 1, "total": 2},
        {"ev": "warning", "session": s, "what": "disk_space_low", "free_bytes": 1, "needed_bytes": 2,
         "reason": "0.00 GB free on the disk of /x; the rest of this session needs about 0.15 GB"},
        {"ev": "frame_verified", "session": s, "lamp": 1, "ok": True, "shift_px": 0.04, "reason": "", "note": "",
         "done": 2, "total": 2},
        {"ev": "session_finished", "job": 3, "session": s, "state": "done"},
    ]
    out = io.StringIO()
    end = _follow(Events(stream), 3, out)
    text = out.getvalue()
    assert end["state"] == "done"
    assert "WARNING, disk space low: 0.00 GB free on the disk of /x" in text
    assert text.index("lamp  0") < text.index("WARNING") < text.index("lamp  1")
