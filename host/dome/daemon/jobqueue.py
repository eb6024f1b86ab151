"""The daemon's job queue, journalled: what is queued, and what was running, survive a restart or a kill -9.

The queue is written atomically to one file in the sessions folder on every change (a job added, taken, finished,
the queue cleared), so after any crash the file holds either the state before the change or after it. A job that
was running when the daemon died comes back as `interrupted`: the daemon decides what to do with it
([daemon] on_restart). A held queue starts nothing until it is released (the operator looks first).
"""
from __future__ import annotations

import dataclasses
import json
import threading
from dataclasses import dataclass, field
from pathlib import Path

from ..atomic import atomic_write_json

SCHEMA = "dome-queue/1"
FILE = ".domed-queue.json"
KINDS = ("capture", "resume", "calibration", "calibration_solve", "exposure_check")


@dataclass
class Job:
    """One unit of the daemon's work. kind: capture (a new session), resume (an existing one), calibration (a
    target captured and solved), calibration_solve (solved from sessions captured before), exposure_check (a few
    lamps shot and measured: docs/exposure.md)."""

    kind: str
    object: str
    job: int = 0                          # its number, given when queued
    operator: str = ""
    notes: str = ""
    lamps: list[int] | None = None        # a capture's lamps (None: every lamp the calibration has)
    session: str | None = None            # the session it shoots (resume: from the start; others: once created)
    calibration: dict | None = None       # calibration and calibration_solve: the run's settings
    sessions: list[str] | None = None     # calibration_solve: the captures to solve from
    wait: bool = False                    # starts only when the operator says so (queue.next, the foot switch)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Job":
        known = {f.name for f in dataclasses.fields(cls)}
        job = cls(**{k: v for k, v in d.items() if k in known})
        if job.kind not in KINDS:
            raise ValueError(f"unknown job kind {job.kind!r}")
        return job


@dataclass
class QueueState:
    """What the file holds."""

    pending: list[Job] = field(default_factory=list)
    current: Job | None = None
    last_id: int = 0


class JobQueue:
    """Jobs in order; one taken at a time by the worker (take), finished by it (finish). Thread-safe."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / FILE
        self._cv = threading.Condition()
        self._state = self._load()
        self.interrupted: Job | None = self._state.current   # running when the daemon last stopped
        self._state.current = None
        self._held: str | None = None
        self._go: int | None = None        # the waiting job the operator has let start (queue.next)
        self._closed = False

    def _load(self) -> QueueState:
        try:
            doc = json.loads(self.path.read_text())
        except FileNotFoundError:
            return QueueState()
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read the job queue {self.path}: {exc} — move it away to start with an empty "
                             "queue") from None
        if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
            raise ValueError(f"{self.path}: schema {doc.get('schema') if isinstance(doc, dict) else None!r}, this "
                             f"software reads {SCHEMA!r}")
        try:
            return QueueState(pending=[Job.from_dict(j) for j in doc.get("pending", [])],
                              current=Job.from_dict(doc["current"]) if doc.get("current") else None,
                              last_id=int(doc.get("last_id", 0)))
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(f"{self.path}: a job that cannot be read ({exc}) — move the file away to start with "
                             "an empty queue") from None

    def _save(self):
        s = self._state
        atomic_write_json(self.path, {"schema": SCHEMA, "last_id": s.last_id,
                                      "current": s.current.as_dict() if s.current else None,
                                      "pending": [j.as_dict() for j in s.pending]})

    # ------------------------------------------------------------------ what the API sees
    def pending(self) -> list[Job]:
        with self._cv:
            return list(self._state.pending)

    @property
    def current(self) -> Job | None:
        return self._state.current

    @property
    def held(self) -> str | None:
        """Why the queue is held (nothing starts until release), or None."""
        return self._held

    @property
    def waiting(self) -> Job | None:
        """The first job, when it waits for the operator (Job.wait) and has not been let go."""
        with self._cv:
            head = self._state.pending[0] if self._state.pending else None
            return head if head is not None and head.wait and self._go != head.job else None

    def holds(self, session_id: str) -> bool:
        """Whether a job for this session is running or queued."""
        with self._cv:
            jobs = self._state.pending + ([self._state.current] if self._state.current else [])
            return any(j.session == session_id for j in jobs)

    # ------------------------------------------------------------------ changes (each written before it counts)
    def add(self, jobs: list[Job], front: bool = False) -> list[Job]:
        with self._cv:
            for j in jobs:
                self._state.last_id += 1
                j.job = self._state.last_id
            self._state.pending = jobs + self._state.pending if front else self._state.pending + jobs
            self._save()
            self._cv.notify_all()
        return jobs

    def clear(self) -> int:
        """Drop every queued job (not the running one); returns how many."""
        with self._cv:
            n = len(self._state.pending)
            self._state.pending = []
            self._save()
            return n

    def hold(self, reason: str):
        with self._cv:
            self._held = reason

    def release(self):
        with self._cv:
            self._held = None
            self._cv.notify_all()

    def go(self) -> Job | None:
        """Let the first job start if it waits for the operator; returns it (None: the first job does not wait)."""
        with self._cv:
            head = self._state.pending[0] if self._state.pending else None
            if head is None or not head.wait:
                return None
            self._go = head.job
            self._cv.notify_all()
            return head

    def _startable(self) -> bool:
        if not self._state.pending or self._held:
            return False
        head = self._state.pending[0]
        return not head.wait or self._go == head.job

    def take(self, timeout: float) -> Job | None:
        """The next job, now running (None after timeout, when held, waiting for the operator, or once closed)."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._closed or self._startable(), timeout):
                return None
            if self._closed:
                return None
            job = self._state.pending.pop(0)
            self._state.current = job
            self._save()
            return job

    def started(self, job: Job):
        """The running job has its session now: written, so a restart knows which session was interrupted."""
        with self._cv:
            self._save()

    def finish(self, job: Job):
        with self._cv:
            if self._state.current is job:
                self._state.current = None
            self._save()

    def close(self):
        with self._cv:
            self._closed = True
            self._cv.notify_all()
