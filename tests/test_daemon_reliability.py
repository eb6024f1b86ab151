"""domed under abuse (issue 39's defects, each with its regression test): readers during a capture, a second
daemon, kill -9 at the end of a session and mid-queue, lamps lists, hostile JSON, too many connections, a loose
token file, a remote Modbus."""
import json
import resource
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dome import stack as st
from dome.client import DaemonError, DomeClient
from dome.session import Session
from dome.sim import synth
from domed_proc import domed_log, refused, start_domed, stop_domed

REAL = Path(__file__).resolve().parents[2] / "shared" / "stacks" / "realrti"


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    return synth.generate(tmp_path_factory.mktemp("stack"), synth.Scene(camera=synth.CameraModel(160, 120)))


def _stop(proc, code=0):
    stop_domed(proc, code)


def _until_finished(c, n=1, timeout=120):
    finished = []
    deadline = time.monotonic() + timeout
    for ev in c.events(timeout=timeout):
        assert time.monotonic() < deadline, "no session_finished in time"
        if ev["ev"] == "session_finished":
            finished.append(ev)
            if len(finished) == n:
                return finished
    raise AssertionError("the event stream ended")


def _rpc(sock, method, **params):
    with DomeClient(str(sock)) as c:
        return c.call(method, **params)


def _rpc_error(sock, method, **params) -> DaemonError:
    with pytest.raises(DaemonError) as e:
        _rpc(sock, method, **params)
    return e.value


def test_a_damaged_session_folder_is_named_and_the_others_still_listed(tmp_path, stack):
    """One session.json cut short (a disk that filled before atomic writes, a hand edit) must not hide every
    session from `dome sessions` and the console."""
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    try:
        with DomeClient(str(sock)) as c:
            c.subscribe()
            c.call("session.start", object="kept", lamps=stack.lamp_indices[:3])
            ev, = _until_finished(c)
        bad = sessions / "20261224-000000-damaged"
        bad.mkdir()
        (bad / "session.json").write_text('{"schema": "dome-sess')
        rows = _rpc(sock, "sessions.list")
        assert [r["id"] for r in rows] == [ev["session"]]
        err = _rpc_error(sock, "session.get", session_id=bad.name)
        assert "session.json is damaged" in str(err) and "restore session.json" in str(err)
    finally:
        _stop(proc)


def test_polling_sessions_while_a_session_is_captured_never_disturbs_it(tmp_path, stack):
    """Defect 1: sessions.list / session.get during a capture deleted the frame being written."""
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    stop = threading.Event()
    polls = [0]

    def poll():
        with DomeClient(str(sock)) as c:
            while not stop.is_set():
                for row in c.call("sessions.list"):
                    c.call("session.get", session_id=row["id"])
                polls[0] += 1
                time.sleep(0.02)
    try:
        with DomeClient(str(sock)) as c:
            c.subscribe()
            pollers = [threading.Thread(target=poll, daemon=True) for _ in range(2)]
            for t in pollers:
                t.start()
            c.call("session.start", object="polled")
            ev, = _until_finished(c)
            stop.set()
            for t in pollers:
                t.join(10)
        assert ev["state"] == "done", ev["reason"]
        s = Session.open(Path(ev["folder"]))
        assert len(s.frames) == 64 and all(r.ok for r in s.frames.values()) and polls[0] > 20
        assert not [e for e in s.read_journal() if e["ev"] == "frame_failed"]
    finally:
        stop.set()
        _stop(proc)


def test_a_second_daemon_on_the_same_sessions_folder_or_socket_is_refused(tmp_path, stack):
    """Defects 2 and 3: a second domed shot the first one's session twice, or took its socket away."""
    sock, sessions, first = start_domed(tmp_path, stack.root, "--no-fit")
    try:
        other = refused(tmp_path, stack.root, "--socket", str(tmp_path / "other.sock"), "--sessions", str(sessions))
        assert other.returncode != 0 and "another domed works there" in other.stderr
        assert f"pid {first.pid}" in other.stderr and "Traceback" not in other.stderr
        same = refused(tmp_path, stack.root, "--socket", str(sock), "--sessions", str(tmp_path / "elsewhere"))
        assert same.returncode != 0 and f"another domed is running on {sock}" in same.stderr
        assert "Traceback" not in same.stderr
        assert _rpc(sock, "status")["state"] == "idle"          # the first one is untouched, still reachable
        assert not (tmp_path / "other.sock").exists()
    finally:
        first.send_signal(signal.SIGKILL)                       # leaves a stale socket and lock file
        first.wait()
    assert sock.exists()
    sock2, _, again = start_domed(tmp_path, stack.root, "--no-fit", sock=sock, sessions=sessions)
    try:
        assert _rpc(sock2, "status")["state"] == "idle"         # a stale socket and lock are no obstacle
    finally:
        _stop(again)


WORKER = """
import sys, serial
from dome import stack as st
from dome.capture import CaptureEngine
from dome.ports import BAUD
from dome.protocol import Link
from dome.session import Session
from dome.sim import DomeSim
stack = st.open_stack(sys.argv[1])
dirs = {im.lamp: stack.lamp(im.lamp).direction for im in stack.images}
session = Session.create(sys.argv[2], object_name="elsewhere", lamps=stack.lamp_indices, light_dirs=dirs)
print(session.id, flush=True)
with DomeSim() as sim:
    with Link(serial.Serial(sim.port, BAUD, timeout=0.05)) as link, sim.simulated_camera(stack) as cam:
        print(CaptureEngine(link, cam, session).run(), flush=True)
"""


def test_a_session_another_process_is_capturing_is_not_resumed(tmp_path, stack):
    """Defect 2, at the session: only the process that owns a running session may shoot it."""
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    worker = subprocess.Popen([sys.executable, "-c", WORKER, str(stack.root), str(sessions)], stdout=subprocess.PIPE,
                              text=True)
    try:
        sid = worker.stdout.readline().strip()
        deadline = time.monotonic() + 60
        while not any(e["ev"] == "frame" for e in Session.open(sessions / sid, check_files=False).read_journal()):
            assert time.monotonic() < deadline and worker.poll() is None
            time.sleep(0.05)
        err = _rpc_error(sock, "session.resume", session_id=sid)
        assert err.code == -32000 and f"being captured or processed by pid {worker.pid}" in str(err)
        row, = [r for r in _rpc(sock, "sessions.list") if r["id"] == sid]
        assert row["state"] == "capturing"
        assert worker.stdout.readline().strip() == "done"
        worker.wait(timeout=30)
        frames = [e for e in Session.open(sessions / sid).read_journal() if e["ev"] == "frame"]
        assert sorted(e["lamp"] for e in frames) == stack.lamp_indices       # each shot once
    finally:
        worker.kill()
        _stop(proc)


def _kill_when(proc, sessions: Path, ready, timeout=90) -> str:
    """kill -9 the daemon as soon as ready(journal) holds for a session's journal; returns the session id."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for p in sessions.iterdir():
            if (p / "journal.jsonl").exists():
                journal = Session(root=p, manifest={}).read_journal()
                if ready(journal):
                    proc.send_signal(signal.SIGKILL)
                    proc.wait()
                    return p.name
        assert proc.poll() is None, domed_log(proc)
        time.sleep(0.002)
    raise AssertionError("the moment to kill never came")


def test_daemon_killed_after_the_last_frame_then_restarted_holds_the_queue_and_resume_finishes(tmp_path, stack):
    """Defect 4: killed after the last frame, a session stayed "capturing" for good and resume said it had
    nothing left. And the queue behind it survives the kill."""
    lamps = list(range(0, 64, 4))
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    _rpc(sock, "queue.add", jobs=[{"object": "killed", "lamps": lamps}, {"object": "behind", "lamps": [1, 2, 3]}])
    sid = _kill_when(proc, sessions, lambda j: len({e["lamp"] for e in j if e["ev"] == "frame"}) == len(lamps))
    before = Session.open(sessions / sid)
    assert before.state in ("capturing", "verifying"), "killed too late to test: the session had finished"
    hashes = {k: r.sha256 for k, r in before.frames.items()}
    assert before.shown_state()[0] == "interrupted"

    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    try:
        st_ = _rpc(sock, "status")
        assert st_["interrupted"] == [sid] and "dome resume SESSION" in st_["queue_held"]
        assert [j["object"] for j in st_["queue"]] == ["behind"]
        row, = [r for r in _rpc(sock, "sessions.list") if r["id"] == sid]
        assert row["state"] == "interrupted" and f"dome resume {sid}" in row["reason"]
        cli = subprocess.run([sys.executable, "-m", "dome.cli", "sessions", "--socket", str(sock)],
                             capture_output=True, text=True, timeout=60)
        assert f"{sid}" in cli.stdout and "interrupted" in cli.stdout
        time.sleep(1.0)
        assert _rpc(sock, "status")["queue"], "a held queue started a job"
        with DomeClient(str(sock)) as c:
            c.subscribe()
            r = c.call("session.resume", session_id=sid)
            assert r["remaining"] == [] and r["state"] == "interrupted"
            done = _until_finished(c, 2)
        assert [(e["session"] == sid, e["state"]) for e in done] == [(True, "done"), (False, "done")]
        after = Session.open(sessions / sid)
        assert {k: r.sha256 for k, r in after.frames.items()} == hashes        # nothing shot again
        assert st.open_stack(after.root).verify_checksums() == []              # the stack manifest, written
        assert (after.root / "export" / "dirs.lp").exists()
        last = after.check_shots[-1]                                           # the check shot it still owed
        assert last["status"] == "ok" and set(last["covers"]) >= set(lamps[-3:])
        assert _rpc(sock, "status")["interrupted"] == [] and _rpc(sock, "status")["queue_held"] is None
    finally:
        _stop(proc)


def test_a_daemon_stopped_mid_capture_says_so_and_resume_finishes_the_session(tmp_path, stack):
    """systemctl stop (SIGTERM) during a capture: domed exits cleanly, its log names the session and how to go on,
    the frames shot are kept, and after the next start `session.resume` shoots only the lamps left."""
    lamps = list(range(0, 64, 2))
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    _rpc(sock, "session.start", object="stopped", lamps=lamps)
    deadline = time.monotonic() + 60
    while True:
        sid = (_rpc(sock, "status").get("session") or {}).get("id")
        if sid and len([e for e in Session.open(sessions / sid, check_files=False).read_journal()
                        if e["ev"] == "frame"]) >= 5:
            break
        assert time.monotonic() < deadline, domed_log(proc)
        time.sleep(0.02)
    _stop(proc)
    assert f"stopping while session {sid} is being shot" in domed_log(proc)
    assert f"`dome resume {sid}`" in domed_log(proc) and "Traceback" not in domed_log(proc)
    before = Session.open(sessions / sid)
    assert before.shown_state()[0] == "interrupted", "stopped too late to test: the session had finished"
    hashes = {k: r.sha256 for k, r in before.frames.items()}
    assert hashes
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    try:
        assert _rpc(sock, "status")["interrupted"] == [sid]
        with DomeClient(str(sock)) as c:
            c.subscribe()
            c.call("session.resume", session_id=sid)
            done = _until_finished(c, 1)
        assert [(e["session"], e["state"]) for e in done] == [(sid, "done")]
        after = Session.open(sessions / sid)
        assert sorted(after.frames) == lamps
        assert all(after.frames[k].sha256 == h for k, h in hashes.items())        # nothing shot again
    finally:
        _stop(proc)


def test_on_restart_resume_finishes_an_interrupted_session_by_itself(tmp_path, stack):
    config = tmp_path / "domed.toml"
    config.write_text('[daemon]\non_restart = "resume"\n')
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit", "--config", str(config))
    _rpc(sock, "session.start", object="mid-session", lamps=list(range(0, 64, 2)))
    sid = _kill_when(proc, sessions, lambda j: len([e for e in j if e["ev"] == "frame"]) >= 10)
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit", "--config", str(config))
    try:
        deadline = time.monotonic() + 120
        while Session.open(sessions / sid, check_files=False).shown_state()[0] != "done":
            assert time.monotonic() < deadline
            time.sleep(0.2)
        s = Session.open(sessions / sid)
        assert len(s.frames) == 32 and s.remaining() == []
    finally:
        _stop(proc)


@pytest.fixture(scope="module")
def domed(tmp_path_factory, stack):
    tmp = tmp_path_factory.mktemp("domed")
    sock, sessions, proc = start_domed(tmp, stack.root, "--no-fit")
    yield sock
    _stop(proc)


@pytest.mark.parametrize("lamps, message", [
    ([0, 0, 0], "lamps: 0 listed more than once"),
    ([True, 1], "lamps: True is not a lamp number"),
    (["3"], "lamps: '3' is not a lamp number"),
    ([1.0], "lamps: 1.0 is not a lamp number"),
    ([99, 100], "lamps: 99, 100 not on the dome (lamps 0..63)"),
    ([], "lamps must be a non-empty list"),
    (list(range(120_000)), "lamps: 120000 entries, but the dome has 64 lamps"),
])
def test_a_bad_lamps_list_is_refused_naming_the_problem(domed, lamps, message):
    """Defect 5: duplicates fired a lamp three times, a boolean went into the manifest, a huge list wedged a job."""
    for method, params in (("session.start", {"object": "x", "lamps": lamps}),
                           ("queue.add", {"jobs": [{"object": "x", "lamps": lamps}]})):
        err = _rpc_error(domed, method, **params)
        assert err.code == -32602 and message in str(err) and len(str(err)) < 300
    assert _rpc(domed, "status")["queue"] == []


def test_other_bad_parameters_are_refused_at_once(domed):
    err = _rpc_error(domed, "calibration.run", spheres=True)
    assert err.code == -32602 and "spheres must be a count" in str(err)
    err = _rpc_error(domed, "session.get", session_id="x" * 5000)
    assert err.code == -32602 and len(str(err)) < 200                          # defect 9: bounded
    with DomeClient(str(domed)) as c:
        c.subscribe()
        c.call("session.start", object="resumed twice", lamps=list(range(0, 64, 2)))
        started = next(ev for ev in c.events(timeout=60) if ev["ev"] == "session_started")
        err = _rpc_error(domed, "session.resume", session_id=started["session"])
        assert err.code == -32000 and "running or queued already" in str(err)
        c.call("session.abort")
        _until_finished(c)
    assert _rpc(domed, "status")["queue"] == []


def test_lamps_the_stack_does_not_have_are_refused(tmp_path):
    """Defect 5: [50] on a 48-lamp stack gave a "done" session with no frames."""
    sock, _, proc = start_domed(tmp_path, REAL / "item9", "--no-fit")
    try:
        err = _rpc_error(sock, "session.start", object="coin", lamps=[3, 50])
        assert err.code == -32602 and "lamps: 50 not among the 48 lamps of the simulated dome's stack" in str(err)
    finally:
        _stop(proc)


def test_a_session_without_a_calibration_on_a_real_dome_is_refused_at_once(tmp_path):
    from dome.daemon import NOT_AVAILABLE, Daemon, DaemonConfig, RpcError, api

    d = Daemon(DaemonConfig(sessions_dir=str(tmp_path / "s"), calibrations_dir=str(tmp_path / "c")))
    with pytest.raises(RpcError, match="no lamp calibration is in force") as e:
        api.call(d, "session.start", object="coin")
    assert e.value.code == NOT_AVAILABLE and d.pending == []


def _raw_lines(sock_path, data: bytes, replies: int) -> list[dict]:
    s = socket.socket(socket.AF_UNIX)
    s.settimeout(10)
    s.connect(str(sock_path))
    s.sendall(data)
    f = s.makefile("rb")
    out = [json.loads(f.readline()) for _ in range(replies)]
    s.close()
    return out


def test_hostile_json_gets_a_parse_error_and_the_connection_stays(domed):
    """Defect 6: JSON nested 1000 deep or a 5000-digit integer dropped the connection with a traceback."""
    deep = b"[" * 1000 + b"]" * 1000 + b"\n"
    digits = b'{"jsonrpc": "2.0", "id": ' + b"9" * 5000 + b', "method": "status"}\n'
    ok = b'{"jsonrpc": "2.0", "id": 3, "method": "status"}\n'
    a, b, c = _raw_lines(domed, deep + digits + ok, 3)
    assert a["error"]["code"] == -32700 and "nested deeper" in a["error"]["message"]
    assert b["error"]["code"] == -32700 and "digits" in b["error"]["message"]
    assert c["result"]["state"] in ("idle", "capturing")


def test_too_many_connections_are_refused_without_a_log_flood(tmp_path, stack):
    """Defect 7: 1100 idle connections exhausted the open files and wrote 405 312 tracebacks in 20 s."""
    def low_limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (256, 256))
    sock, _, proc = start_domed(tmp_path, stack.root, "--no-fit", preexec_fn=low_limit)
    conns = []
    try:
        for _ in range(300):
            s = socket.socket(socket.AF_UNIX)
            s.settimeout(10)
            for _ in range(200):
                try:
                    s.connect(str(sock))
                    break
                except BlockingIOError:        # (the listen backlog is full for a moment)
                    time.sleep(0.01)
            conns.append(s)
        replies: dict[socket.socket, bytes] = {}
        deadline = time.monotonic() + 30
        while len(replies) < 300 - 64 and time.monotonic() < deadline:
            ready, _, _ = select.select([s for s in conns if s not in replies], [], [], 0.5)
            for s in ready:
                replies[s] = s.recv(4096)
        assert len(replies) == 300 - 64                  # the cap, and every one over it answered
        assert all(b"too many connections" in data for data in replies.values())
        for s in conns:
            s.close()
        conns = []
        time.sleep(0.5)
        assert _rpc(sock, "status")["state"] == "idle"
    finally:
        for s in conns:
            s.close()
        stop_domed(proc)
        err = domed_log(proc)
    assert "Traceback" not in err and "Too many open files" not in err and err.count("refused") < 10


def test_modbus_on_a_remote_address_needs_allow_remote(tmp_path, stack):
    """Defect 8: Modbus, which has no authentication, listened on 0.0.0.0 without a word."""
    r = refused(tmp_path, stack.root, "--socket", str(tmp_path / "m.sock"), "--sessions", str(tmp_path / "s"),
                "--modbus", "0.0.0.0:5020")
    assert r.returncode != 0 and "allow_remote = true" in r.stderr and "Traceback" not in r.stderr


def test_a_session_killed_while_fitting_is_fitted_by_resume(tmp_path, stack):
    """Defect 4: the fit is owed too. A session captured, then journalled as fitting when its daemon died (as the
    journal of one killed during its fit reads), is resumed by a daemon that fits: nothing is shot, the fit runs."""
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    with DomeClient(str(sock)) as c:
        c.subscribe()
        c.call("session.start", object="to fit", lamps=list(range(0, 64, 4)))
        ev, = _until_finished(c)
    _stop(proc)
    s = Session.open(Path(ev["folder"]))
    s.set_state("fitting")                  # what the journal says when the daemon dies during the fit
    assert Session.open(s.root).shown_state()[0] == "interrupted"
    sock, sessions, proc = start_domed(tmp_path, stack.root)
    try:
        with DomeClient(str(sock)) as c:
            c.subscribe()
            c.call("session.resume", session_id=s.id)
            seen = []
            for e in c.events(timeout=300):
                seen.append(e["ev"])
                if e["ev"] == "session_finished":
                    break
        assert e["state"] == "done" and "fit_finished" in seen and "frame_captured" not in seen
        assert (s.root / "fit" / "normals.exr").exists()
    finally:
        _stop(proc)


@pytest.mark.parametrize("begun", [False, True], ids=["no-folder", "folder-begun"])
def test_a_job_killed_before_its_session_existed_is_shot_once_into_the_session_named_for_it(tmp_path, stack, begun):
    """The soak found a job shot into two sessions: killed after its session's folder was made but before the queue
    knew its name, the restarted daemon queued it again and made a second. Now the name is in the queue's file
    first; a daemon killed before the folder (or before its manifest) shoots the job once, under that name."""
    from dome.daemon.jobqueue import Job, JobQueue

    sessions = tmp_path / "sessions"
    sessions.mkdir()
    q = JobQueue(sessions)
    q.add([Job(kind="capture", object="once", lamps=[0, 1, 2, 3])])
    job = q.take(timeout=1)
    job.session = "20261223-000000-once"
    q.started(job)                                       # (killed here: no finish)
    if begun:
        (sessions / job.session / "original").mkdir(parents=True)
    sock, _, proc = start_domed(tmp_path, stack.root, "--no-fit")
    try:
        deadline = time.monotonic() + 60
        while not any(r["state"] == "done" for r in _rpc(sock, "sessions.list")):
            assert time.monotonic() < deadline
            time.sleep(0.2)
        rows = _rpc(sock, "sessions.list")
        assert [(r["id"], r["object"], r["frames"]) for r in rows] == [(job.session, "once", 4)]
        assert [p.name for p in sessions.iterdir() if p.is_dir()] == [job.session]
    finally:
        _stop(proc)
