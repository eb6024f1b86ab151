"""One capture session: the controller fires each lamp, the camera delivers, every frame is stored and verified as
it arrives, failed frames are re-shot (bounded), and the session ends done or with a plain reason.

Its rooms, whose imports go one way (engine → the others; none imports engine): policy.py (what a session may
do), plan.py (the sequence's shots, check-shot spacing, disk needed: pure functions), trust.py (what the run may
still believe, and the one stop reason), items.py (the typed values passed between threads), pipeline.py (the
store → verify → record threads), outbox.py (the journal and the events, in order), recorder.py (the record
thread's verdicts), camera_watch.py (waiting for files, strays, a camera coming back), engine.py (the run loop)."""
from .engine import STOPPED, CaptureEngine
from .plan import space_needed
from .policy import STATUS_ADVICE, CapturePolicy

__all__ = ["STOPPED", "CaptureEngine", "CapturePolicy", "STATUS_ADVICE", "space_needed"]
