"""A campaign fitted on a real Dask cluster: `dask scheduler` and two `dask worker` processes started here on
localhost, `dome fit STACK… --scheduler` submitting to them, one worker killed while it fits: every stack is still
fitted, once, by the survivor; the summary names what failed."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dome import stack as st
from dome.fit import read_map
from dome.sim import synth

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask(*args, log: Path) -> subprocess.Popen:
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    return subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            env=env, start_new_session=True)


@pytest.fixture
def cluster(tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [_dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
                   log=tmp_path / "scheduler.log")]
    procs += [_dask("worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--name", f"w{i}",
                    log=tmp_path / f"worker{i}.log") for i in range(2)]
    from distributed import Client
    client = Client(address, timeout=30, set_as_default=False)
    try:
        client.wait_for_workers(2, timeout=60)
        yield address, client
    finally:
        client.close()
        for p in procs:                           # (a worker without its scheduler would keep trying to reach it)
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _stacks(root: Path, n: int) -> list[Path]:
    cam = synth.CameraModel(width=160, height=120, field_mm=64.0)
    return [synth.generate(root / f"obj{i}", synth.Scene(camera=cam, lobe=synth.Lobe(kind="ggx"), seed=10 + i),
                           name=f"obj{i}").root for i in range(n)]


def _mean_error(stack_root: Path, fit: Path) -> float:
    s = st.open_stack(stack_root)
    tn = st.read_image(s.root / s.truth["normals"])
    mask = st.read_image(s.root / s.truth["mask"])[..., 0] > 0.5
    n = read_map(fit, "normals.exr")
    cos = np.clip(np.sum(n * tn, axis=-1), -1, 1)
    return float(np.degrees(np.arccos(cos))[mask].mean())


def test_a_campaign_survives_a_worker_killed_mid_fit(cluster, tmp_path):
    address, client = cluster
    sources = _stacks(tmp_path / "stacks", 4)
    out = tmp_path / "fits"
    cmd = [sys.executable, "-m", "dome.cli", "fit", *map(str, sources), "--scheduler", address, "--out", str(out),
           "--export", "none", "--no-report"]
    pids = client.run(os.getpid)                   # {worker address: its process}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # The first worker seen fitting a stack is killed outright (no nanny restarts it).
    victim = None
    deadline = time.monotonic() + 120
    while victim is None and time.monotonic() < deadline and proc.poll() is None:
        busy = [w for w, tasks in client.processing().items() if tasks]
        if busy:
            victim = busy[0]
        else:
            time.sleep(0.05)
    assert victim is not None, "no worker ever took a fit"
    pid = pids[victim]
    time.sleep(0.3)                               # (into the fit, not before it)
    os.kill(pid, signal.SIGKILL)
    killed_at = time.time()
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout + stderr
    assert "fitted 4 of 4 stacks" in stdout, stdout
    survivor = [w for w in client.scheduler_info()["workers"] if w != victim]
    assert len(survivor) == 1
    by = {}
    for src in sources:
        fit = out / src.name
        assert _mean_error(src, fit) < 3.0
        by.setdefault(json.loads((fit / "fit.json").read_text())["worker"], []).append(fit)
    # Each stack fitted once, where it ran: what the victim finished, it finished before it died; the stack it was
    # fitting, and every one after, the survivor did.
    assert set(by) <= {victim, survivor[0]} and len(by.get(survivor[0], [])) >= 1
    for fit in by.get(victim, []):
        assert (fit / "fit.json").stat().st_mtime < killed_at


def test_a_batch_reports_each_failure_and_fits_the_rest(cluster, tmp_path):
    address, _ = cluster
    good = _stacks(tmp_path / "stacks", 1)[0]
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "stack.json").write_text("{not json")
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(good), str(broken), "--scheduler", address,
                        "--out", str(tmp_path / "fits"), "--export", "none", "--no-report"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert "fitted 1 of 2 stacks" in r.stdout
    assert f"FAILED {broken}" in r.stderr and "run `dome fit` on those again" in r.stderr
    assert (tmp_path / "fits" / "obj0" / "normals.exr").exists()


def test_an_unreachable_scheduler_is_told_plainly(tmp_path):
    src = _stacks(tmp_path / "stacks", 1)[0]
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(src), "--scheduler",
                        f"tcp://127.0.0.1:{_free_port()}", "--export", "none"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "no Dask scheduler answers at" in r.stderr and "dask scheduler" in r.stderr
    assert "Traceback" not in r.stderr


def _capture_with_config(tmp_path: Path, stack_root: Path, config: str) -> list[dict]:
    from domed_proc import capture_events, start_domed, stop_domed

    (tmp_path / "domed.toml").write_text(config)
    sock, _, proc = start_domed(tmp_path, stack_root, "--config", str(tmp_path / "domed.toml"))
    try:
        return capture_events(sock, list(range(0, 64, 4)))
    finally:
        stop_domed(proc)


def test_the_daemon_sends_its_fit_after_capture_to_the_cluster(cluster, tmp_path):
    address, client = cluster
    src = _stacks(tmp_path / "stacks", 1)[0]
    seen = _capture_with_config(tmp_path, src, f'[fit]\nscheduler = "{address}"\n')
    done = [e for e in seen if e["ev"] == "fit_finished"]
    assert len(done) == 1 and done[0]["worker"] in client.scheduler_info()["workers"], seen
    fit = Path(done[0]["folder"])
    assert json.loads((fit / "fit.json").read_text())["worker"] == done[0]["worker"]
    assert (fit / "index.html").exists()         # (its report made there too)
    assert seen[-1]["state"] == "done" and not [e for e in seen if e.get("what") == "fit_cluster_unavailable"]
    assert any(e["ev"] == "export_finished" for e in seen)
    # The campaign command finds that session in the sessions folder by date, and fits it again there.
    today = time.strftime("%Y-%m-%d")
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", "--sessions-dir", str(tmp_path / "sessions"),
                        "--since", today, "--scheduler", address, "--export", "none"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "fitted 1 of 1 stacks" in r.stdout and str(fit) in r.stdout, r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", "--sessions-dir", str(tmp_path / "sessions"),
                        "--since", "2999-01-01"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no stack to fit" in r.stderr and "before 2999-01-01" in r.stderr


def test_without_its_cluster_the_daemon_fits_here_and_says_so(tmp_path):
    src = _stacks(tmp_path / "stacks", 1)[0]
    seen = _capture_with_config(tmp_path, src, f'[fit]\nscheduler = "tcp://127.0.0.1:{_free_port()}"\n')
    warned = [e for e in seen if e.get("what") == "fit_cluster_unavailable"]
    assert len(warned) == 1 and "fitting here instead" in warned[0]["reason"]
    done = [e for e in seen if e["ev"] == "fit_finished"]
    assert len(done) == 1 and done[0]["worker"] == "here"
    assert (Path(done[0]["folder"]) / "normals.exr").exists()
