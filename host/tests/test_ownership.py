"""Who may change a session: reading never does; one process owns a session (and one daemon its folder) while it
works there, and a crash gives it up. The daemon's queue survives a kill."""
import os
import signal
import subprocess
import sys
import time

import pytest

from dome.daemon.jobqueue import Job, JobQueue
from dome.ownership import OwnedElsewhere, OwnerLock, held_by
from dome.session import Session, SessionBusy

HOLDER = """
import sys, time
from dome.session import Session
s = Session.open(sys.argv[1]); s.claim(); s.set_state("capturing")
print("held", flush=True); time.sleep(60)
"""


def _session(tmp_path):
    return Session.create(tmp_path / "sessions", object_name="coin", lamps=[0, 1, 2],
                          light_dirs={k: [0.0, 0.0, 1.0] for k in range(3)})


def _hold(root):
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(root)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_reading_a_session_leaves_its_temp_files_and_only_its_owner_clears_them(tmp_path):
    s = _session(tmp_path)
    part = s.root / "original" / ".lamp01.jpg.part4242"          # a frame being written (atomic.py)
    tmp = s.root / "linear" / ".lamp01.tif.tmp4242.tif"          # a linear copy (older versions' name)
    (s.root / "export" / "relight").mkdir(parents=True)
    spool = s.root / "export" / "relight" / ".hsh.spool.part4242.spool"    # a killed export's RTI fit
    part.write_bytes(b"half a frame")
    tmp.write_bytes(b"half a copy")
    spool.write_bytes(b"coefficients")
    for _ in range(3):
        again = Session.open(s.root)
        again.shown_state(), again.verification_report(), again.owner()
        Session.open(s.root, check_files=False)
    assert part.exists() and tmp.exists() and spool.exists()
    with Session.open(s.root).claimed():                          # the owner, before it writes anything
        assert not part.exists() and not tmp.exists() and not spool.exists()


def test_a_session_owned_by_another_process_cannot_be_claimed_until_that_process_dies(tmp_path):
    s = _session(tmp_path)
    proc = _hold(s.root)
    try:
        seen = Session.open(s.root)
        assert f"pid {proc.pid}" in seen.owner()
        assert seen.shown_state()[0] == "capturing"               # running, elsewhere
        with pytest.raises(SessionBusy, match=rf"session {s.id} is in use by pid {proc.pid}"):
            seen.claim()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    dead = Session.open(s.root)                                   # the kernel dropped the lock with its holder
    assert dead.owner() is None
    state, reason = dead.shown_state()
    assert state == "interrupted" and "stopped while capturing" in reason and f"dome resume {s.id}" in reason
    with dead.claimed():
        assert dead.owner() is not None and dead.shown_state()[0] == "capturing"   # (ours now)


def test_claims_nest_within_one_session_object(tmp_path):
    s = _session(tmp_path)
    with s.claimed():
        with s.claimed():
            pass
        assert s.owner() is not None          # the outer claim still holds
    assert s.owner() is None


def test_a_folder_lock_names_its_holder_and_a_reader_never_creates_one(tmp_path):
    assert held_by(tmp_path / ".lock") is None and not (tmp_path / ".lock").exists()
    a = OwnerLock(tmp_path / ".lock").acquire("the folder")
    with pytest.raises(OwnedElsewhere, match=rf"the folder is in use by pid {os.getpid()}"):
        OwnerLock(tmp_path / ".lock").acquire("the folder", wait_s=0.1)   # (flock: per open file, even here)
    a.release()
    assert held_by(tmp_path / ".lock") is None
    OwnerLock(tmp_path / ".lock").acquire("the folder").release()


def test_the_queue_and_the_running_job_survive_a_restart(tmp_path):
    q = JobQueue(tmp_path)
    q.add([Job(kind="capture", object="coin A", lamps=[1, 2]), Job(kind="capture", object="coin B"),
           Job(kind="capture", object="coin C", operator="AB")])
    running = q.take(timeout=1)
    running.session = "20261223-coin-A"
    q.started(running)
    # (no finish: the daemon is killed here)
    after = JobQueue(tmp_path)
    assert after.interrupted == running and after.interrupted.lamps == [1, 2]
    assert [(j.job, j.object, j.operator) for j in after.pending()] == [(2, "coin B", ""), (3, "coin C", "AB")]
    new, = after.add([Job(kind="capture", object="coin D")])
    assert new.job == 4                       # numbers go on
    after.hold("look first")
    assert after.take(timeout=0.1) is None    # held: nothing starts
    after.release()
    assert after.take(timeout=0.1).object == "coin B"


def test_a_damaged_queue_file_is_refused_with_what_to_do(tmp_path):
    (tmp_path / ".domed-queue.json").write_text('{"schema": "dome-queue/1", "pending": [{"kind": "melt"}]}')
    with pytest.raises(ValueError, match="move the file away"):
        JobQueue(tmp_path)


def test_a_kill_between_writes_leaves_the_queue_file_whole(tmp_path):
    """Many writers killed at random moments: every file left is a whole queue (atomic writes)."""
    script = ("import sys\nfrom dome.daemon.jobqueue import Job, JobQueue\nq = JobQueue(sys.argv[1])\n"
              "while True:\n    q.add([Job(kind='capture', object='x' * 5000)])\n    q.take(0)\n")
    for i in range(5):
        proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)])
        time.sleep(0.4 + 0.1 * i)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        JobQueue(tmp_path)                    # (raises on a partial file)


def test_every_kind_of_notification_comes_from_its_event():
    from dome.daemon.notify import KINDS, notification_for

    events = {
        "session_done": {"ev": "session_finished", "state": "done", "session": "s1", "object": "coin", "folder": "/f"},
        "session_needs_attention": {"ev": "session_finished", "state": "needs_attention", "session": "s1",
                                    "object": "coin", "reason": "lamp 12 did not fire"},
        "calibration_failed": {"ev": "calibration_failed", "reason": "2 lamp(s) could not be calibrated",
                               "problems": ["lamp 3: no highlight"]},
        "disk_low": {"ev": "warning", "what": "disk_space_low", "reason": "1.2 GB free"},
        "controller_lost": {"ev": "fault", "what": "controller_lost", "session": "s1", "reason": "port gone"},
        "sessions_interrupted": {"ev": "warning", "what": "sessions_interrupted", "reason": "1 session(s)"},
    }
    assert set(events) == set(KINDS)
    for kind, ev in events.items():
        n = notification_for(ev)
        assert n.kind == kind and n.title.startswith("dome: ")
    assert "lamp 12 did not fire" in notification_for(events["session_needs_attention"]).body
    assert "lamp 3: no highlight" in notification_for(events["calibration_failed"]).body
    job = notification_for({"ev": "fault", "what": "job_failed", "job": 4, "reason": "the dome is open"})
    assert job.kind == "session_needs_attention" and job.body == "the dome is open"
    assert notification_for({"ev": "frame_verified", "lamp": 3}) is None
    assert notification_for({"ev": "fault", "what": "camera_replugged"}) is None
