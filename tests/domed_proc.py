"""domed as a real process on the simulated dome, for the daemon's end-to-end tests."""
import socket
import subprocess
import sys
import time
from pathlib import Path


def start_domed(tmp_path: Path, stack_root, *extra, sessions: Path | None = None, sock: Path | None = None,
                preexec_fn=None) -> tuple[Path, Path, subprocess.Popen]:
    """Start domed --sim STACK; returns (socket, sessions folder, process) once the socket is there. Its stderr
    goes to a file (domed_log reads it): a pipe nobody reads fills, and a daemon blocked writing its log hangs, or
    aborts at exit when a thread holds the stream's lock."""
    sock = sock or tmp_path / "domed.sock"
    sessions = sessions or tmp_path / "sessions"
    log_path = tmp_path / f"domed-{time.monotonic_ns()}.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "dome.daemon", "--sim", str(stack_root), "--socket",
                                 str(sock), "--sessions", str(sessions), "--calibrations", str(tmp_path / "cal"),
                                 *extra], stderr=log, text=True, preexec_fn=preexec_fn)
    proc.log_path = log_path
    deadline = time.monotonic() + 30
    while True:                 # (answering: a stale socket file from a killed daemon may be there before)
        assert proc.poll() is None and time.monotonic() < deadline, f"domed did not start: {domed_log(proc)}"
        try:
            with socket.socket(socket.AF_UNIX) as s:
                s.settimeout(5)
                s.connect(str(sock))
                s.sendall(b'{"jsonrpc": "2.0", "id": 0, "method": "status"}\n')
                if s.makefile("rb").readline():
                    return sock, sessions, proc
        except OSError:
            pass
        time.sleep(0.05)


def domed_log(proc: subprocess.Popen) -> str:
    """What a domed started by start_domed has written to its stderr so far."""
    return proc.log_path.read_text(errors="replace")


def stop_domed(proc: subprocess.Popen, code: int = 0) -> None:
    """SIGTERM, and the daemon must exit with `code` (0: cleanly); its log is in the message when it does not."""
    proc.terminate()
    rc = proc.wait(timeout=30)
    assert rc == code, f"domed exited with {rc}; its log ends:\n{domed_log(proc)[-4000:]}"


def refused(tmp_path: Path, stack_root, *args, timeout=60) -> subprocess.CompletedProcess:
    """Run a domed that is expected to refuse to start; returns its finished process."""
    return subprocess.run([sys.executable, "-m", "dome.daemon", "--sim", str(stack_root),
                           "--calibrations", str(tmp_path / "cal"), *args],
                          capture_output=True, text=True, timeout=timeout)


def capture_events(sock: Path, lamps: list[int], object_name: str = "coin") -> list[dict]:
    """Start a session of `lamps` through the daemon at `sock` and return every event up to its session_finished."""
    from dome.client import DomeClient

    with DomeClient(str(sock)) as c:
        c.subscribe()
        c.call("session.start", object=object_name, lamps=lamps)
        seen = []
        for ev in c.events():
            seen.append(ev)
            if ev["ev"] == "session_finished":
                return seen
    return seen
