"""domed as a real process on the simulated dome: sessions through the socket API, and bad requests."""
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dome import stack as st
from dome.client import DaemonError, DomeClient
from dome.session import Session
from dome.sim import synth
from domed_proc import capture_events, start_domed, stop_domed


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    return synth.generate(tmp_path_factory.mktemp("stack"), synth.Scene(camera=synth.CameraModel(160, 120)))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_captured_session_is_fitted_by_the_daemon(tmp_path, stack):
    sock, sessions, proc = start_domed(tmp_path, stack.root)
    try:
        events = capture_events(sock, list(range(0, 64, 2)))
        ev, seen = events[-1], [e["ev"] for e in events]
        assert ev["state"] == "done" and "fit_finished" in seen and "fit_progress" in seen
        assert seen.index("fit_finished") < seen.index("export_finished")     # ([export] formats: lp by default)
        lp = Path(ev["folder"]) / "export" / "lp"
        assert len(list(lp.glob("lamp*.jpg"))) == 32 and (lp / "dirs.lp").exists() and (lp / "lights.dome").exists()
        fit = Path(ev["folder"]) / "fit"
        for f in ("normals.exr", "albedo.exr", "pa.exr", "index.html", "normals.png"):
            assert (fit / f).exists(), f
        m = json.loads((fit / "fit.json").read_text())
        assert len(m["lamps"]) == 32 and m["stats"]["valid_fraction"] > 0.9
        assert Session.open(Path(ev["folder"])).state == "done"
        assert (fit / "lampcheck.json").exists()            # (the lamp check runs after every fit)
    finally:
        stop_domed(proc)


def test_a_lamp_knocked_since_its_calibration_is_warned_of_after_the_fit(tmp_path):
    """The dome's lamp 22 is 5 mm from where its record says (the replayed stack is rendered with it moved, its
    record keeps the old place): the fit after the capture names it in a lamp_moved warning, and dome verify
    says to re-calibrate it."""
    from dome.nominal import DomeGeometry

    nominal = DomeGeometry().nominal_positions()
    true = nominal.copy()
    u = nominal[22] / np.linalg.norm(nominal[22])
    across = np.cross(u, [0.0, 0.0, 1.0])
    true[22] += 5.0 * across / np.linalg.norm(across)
    knocked = synth.generate(tmp_path / "knocked", synth.Scene(
        camera=synth.CameraModel(320, 240), lobe=synth.Lobe(kind="none"),
        relief=synth.Relief(gold_albedo=(0.5, 0.4, 0.3), silver_albedo=(0.4, 0.4, 0.4)),
        lamp_positions_mm=true.tolist()))
    record = json.loads((knocked.root / "stack.json").read_text())
    lamp = next(x for x in record["lamps"] if x["index"] == 22)
    lamp["position_mm"] = nominal[22].tolist()
    lamp["direction"] = (nominal[22] / np.linalg.norm(nominal[22])).tolist()
    (knocked.root / "stack.json").write_text(json.dumps(record))
    sock, sessions, proc = start_domed(tmp_path, knocked.root)
    try:
        with DomeClient(str(sock)) as c:
            c.subscribe()
            c.call("session.start", object="tile", lamps=list(range(64)))
            warnings = []
            for ev in c.events():
                if ev["ev"] == "warning" and ev["what"] == "lamp_moved":
                    warnings.append(ev)
                if ev["ev"] in ("fit_finished", "fit_failed"):
                    assert ev["ev"] == "fit_finished", ev
                    session = ev["session"]
                    break
        assert len(warnings) == 1 and warnings[0]["lamps"] == [22] and warnings[0]["session"] == session
        assert "lamp 22 looks" in warnings[0]["reason"] and "dome calibrate --lamps 22" in warnings[0]["reason"]
        r = subprocess.run([sys.executable, "-m", "dome.cli", "verify", str(sessions / session)],
                           capture_output=True, text=True, timeout=60)
        assert "LAMP CHECK: lamp 22 looks" in r.stdout, r.stdout + r.stderr
    finally:
        stop_domed(proc)


def raw(sock, data: bytes, read=True) -> list[dict]:
    s = socket.socket(socket.AF_UNIX)
    s.connect(str(sock))
    try:
        s.sendall(data)
    except (BrokenPipeError, ConnectionResetError):
        pass  # the daemon hung up on an oversized message, as it should; its reply may still be readable
    s.settimeout(5)
    out = b""
    if read:
        try:
            while not out.endswith(b"\n") or out.count(b"\n") < data.count(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                out += chunk
        except socket.timeout:
            pass
    s.close()
    return [json.loads(x) for x in out.splitlines() if x.strip()]


def test_queue_of_objects_captured_unattended(domed):
    sock, sessions, _ = domed
    with DomeClient(str(sock)) as c:
        c.subscribe()
        r = c.call("queue.add", jobs=[{"object": "coin A"}, {"object": "coin B", "lamps": [0, 10, 20, 30]}])
        assert r["queued"] == 2
        finished = []
        for ev in c.events():
            if ev["ev"] == "session_finished":
                finished.append(ev)
                if len(finished) == 2:
                    break
        assert [e["state"] for e in finished] == ["done", "done"]
        listed = c.call("sessions.list")
        assert sorted((x["object"], x["frames"]) for x in listed) == [("coin A", 64), ("coin B", 4)]
        got = c.call("session.get", session_id=finished[1]["session"])
        assert [v["status"] for v in got["verification"]] == ["ok"] * 4
        assert [(x["lamp"], x["status"], x["after_frames"]) for x in got["check_shots"]] == [(0, "ok", 4)]
        first = c.call("session.get", session_id=finished[0]["session"])["check_shots"]
        assert [x["after_frames"] for x in first] == [16, 32, 48, 64] and {x["status"] for x in first} == {"ok"}
        assert c.call("status")["state"] == "idle"


def test_a_restarted_daemon_shows_the_last_session_of_its_folder(tmp_path, stack):
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    try:
        with DomeClient(str(sock)) as c:
            assert c.call("status")["last_session"] is None          # an empty folder: none
        done = [e for e in capture_events(sock, [0, 20], "seal") if e["ev"] == "session_finished"][0]
    finally:
        stop_domed(proc)
    # a folder after it by name that is no session (its record unreadable) is passed over
    broken = sessions / "99991231-235959-broken"
    broken.mkdir()
    (broken / "session.json").write_text("{not json")
    sock, _, proc = start_domed(tmp_path, stack.root, "--no-fit", sessions=sessions)
    try:
        with DomeClient(str(sock)) as c:
            st_ = c.call("status")
            assert st_["state"] == "idle" and st_["session"] is None
            assert st_["last_session"] == {"id": done["session"], "object": "seal"}
    finally:
        stop_domed(proc)


def test_abort_and_resume_through_the_api(domed):
    sock, sessions, _ = domed
    with DomeClient(str(sock)) as c:
        c.subscribe()
        c.call("session.start", object="interrupted")
        aborted = False
        for ev in c.events():
            if ev["ev"] == "frame_verified" and ev["done"] >= 5 and not aborted:   # (later events may be queued)
                assert c.call("session.abort")["aborting"] == ev["session"]
                aborted = True
            if ev["ev"] == "session_finished":
                break
        assert ev["state"] == "aborted"
        sid = ev["session"]
        s = Session.open(sessions / sid)
        assert 5 <= len(s.frames) < 64
        r = c.call("session.resume", session_id=sid)
        assert len(r["remaining"]) == 64 - len(s.frames)
        for ev in c.events():
            if ev["ev"] == "session_finished":
                break
        assert ev["state"] == "done" and len(Session.open(sessions / sid).frames) == 64


def test_bad_requests_get_errors_and_the_daemon_stays_up(domed):
    sock, _, proc = domed
    assert raw(sock, b"{nope\n")[0]["error"]["code"] == -32700
    assert raw(sock, b'{"id": 1, "method": "status"}\n')[0]["error"]["code"] == -32600  # no jsonrpc 2.0
    assert raw(sock, b'{"jsonrpc": "2.0", "id": 2, "method": "melt"}\n')[0]["error"]["code"] == -32601
    r = raw(sock, b'{"jsonrpc": "2.0", "id": 3, "method": "session.start", "params": {"object": 5}}\n')[0]
    assert r["error"]["code"] == -32602 and "object" in r["error"]["message"]
    r = raw(sock, b'{"jsonrpc": "2.0", "id": 4, "method": "session.start", "params": {"object": "x", "lamps": [99]}}\n')
    assert r[0]["error"]["code"] == -32602
    r = raw(sock, b'{"jsonrpc": "2.0", "id": 5, "method": "status", "params": [1, 2]}\n')[0]
    assert r["error"]["code"] == -32602
    r = raw(sock, b'{"jsonrpc": "2.0", "id": 6, "method": "session.get", "params": {"session_id": "../etc"}}\n')[0]
    assert r["error"]["code"] == -32602
    r = raw(sock, b'{"jsonrpc": "2.0", "id": 7, "method": "session.resume", "params": {"session_id": "nope"}}\n')[0]
    assert r["error"]["code"] == -32001
    r = raw(sock, b'{"jsonrpc": "2.0", "id": 8, "method": "calibration.run", "params": {"target": 3}}\n')[0]
    assert r["error"]["code"] == -32602 and "target must be" in r["error"]["message"]
    r = raw(sock, b'{"jsonrpc": "2.0", "id": 8, "method": "calibration.get"}\n')[0]
    assert r["error"]["code"] == -32001 and "no calibration" in r["error"]["message"]
    assert raw(sock, b'{"jsonrpc": "2.0", "method": "status"}\n', read=False) == []  # a notification: no reply
    big = b'{"jsonrpc": "2.0", "id": 9, "method": "status", "params": {"x": "' + b"a" * (2 << 20) + b'"}}\n'
    r = raw(sock, big)
    assert r and r[0]["error"]["code"] == -32600 and "longer than" in r[0]["error"]["message"]
    # a subscriber that vanishes mid-stream, while a session runs
    s = socket.socket(socket.AF_UNIX)
    s.connect(str(sock))
    s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "subscribe"}\n{"jsonrpc": "2.0", "id": 2, "method": '
              b'"session.start", "params": {"object": "vanishing", "lamps": [1, 2, 3]}}\n')
    time.sleep(0.3)
    s.close()
    with DomeClient(str(sock)) as c:
        deadline = time.monotonic() + 30
        while c.call("status")["state"] != "idle" or c.call("status")["queue"]:
            assert time.monotonic() < deadline
            time.sleep(0.2)
        done = [x for x in c.call("sessions.list") if x["object"] == "vanishing"]
        assert done and done[0]["state"] == "done"
    assert proc.poll() is None


def test_cli_capture_and_verify_json(domed):
    sock, sessions, _ = domed
    r = subprocess.run([sys.executable, "-m", "dome.cli", "capture", "--socket", str(sock), "--object", "cli coin",
                        "--lamps", "3,4,5"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    folder = r.stdout.strip().splitlines()[-1]
    assert folder.endswith("cli-coin")
    assert "check shot (lamp 3 again) for lamps 3-5: " in r.stdout and ", in register" in r.stdout
    v = subprocess.run([sys.executable, "-m", "dome.cli", "verify", folder, "--json"], capture_output=True,
                       text=True, timeout=60)
    report = json.loads(v.stdout)
    assert v.returncode == 0 and [x["lamp"] for x in report] == [3, 4, 5]
    assert set(report[0]) >= {"lamp", "status", "shift_px", "reason"}


def test_cli_says_what_to_do_without_a_daemon(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dome.cli", "status", "--socket", str(tmp_path / "none.sock")],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "domed is not running" in r.stderr


def test_example_unattended_script(domed, tmp_path):
    sock, _, _ = domed
    objects = tmp_path / "objects.txt"
    objects.write_text("# tonight\nfirst\nsecond\n")
    r = subprocess.run([sys.executable, "examples/unattended.py", str(objects), "--socket", str(sock)],
                       capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().endswith("2/2 sessions done")


def test_config_file_documented_defaults_load():
    from dome.daemon import DaemonConfig

    cfg = DaemonConfig.load(Path(__file__).resolve().parents[1] / "docs" / "domed.toml")
    assert cfg.controller_port == "/dev/dome" and cfg.policy.max_shots_per_lamp == 3
    assert cfg.policy.trigger == "CONTROLLER" and cfg.export_formats == ["lp"]
    assert cfg.policy.verify.shift_limit_px == 0.5 and cfg.policy.verify.fiducial_box is None
    assert cfg.policy.verify.registration_method == "nearest-lamp" and cfg.policy.verify.model_shift_limit_px == 0.12
    assert cfg.policy.check_shot_every == 16 and cfg.policy.verify.check_shot_limit_px == 0.1


def test_config_file_with_an_unknown_registration_method_is_refused(tmp_path):
    from dome.daemon import DaemonConfig

    bad = tmp_path / "domed.toml"
    bad.write_text('[verify]\nregistration_method = "optical-flow"\n')
    with pytest.raises(ValueError, match=r"\[verify\].*use one of nearest-lamp, lighting-model"):
        DaemonConfig.load(bad)


@pytest.mark.parametrize("value", ["-1", "2.5", '"often"'])
def test_config_file_with_a_bad_check_shot_interval_is_refused(tmp_path, value):
    from dome.daemon import DaemonConfig

    bad = tmp_path / "domed.toml"
    bad.write_text(f"[capture]\ncheck_shot_every = {value}\n")
    with pytest.raises(ValueError, match=r"check_shot_every.*whole number of frames, 0 for none but one"):
        DaemonConfig.load(bad)


@pytest.mark.parametrize("key, value, message, good", [
    *[("camera_cycle_s", v, r"camera_cycle_s.*release-to-ready time in seconds", 0.7)
      for v in ["0", "-0.05", '"fast"', "true"]],
    *[("reserve_bytes", v, r"reserve_bytes.*bytes to keep free beyond what a session needs", 0)
      for v in ["-1", "1.5e9", '"2G"', "true"]],
    *[("hdr", v, r'hdr.*one of "auto", "off", "always"', '"always"') for v in ['"on"', "true", "1"]],
    *[("hdr_clip_share", v, r"hdr_clip_share.*share of a frame's pixels at full scale", 0.01)
      for v in ["-0.1", "1", '"0.2 %"']],
    *[("hdr_budget", v, r"hdr_budget.*share of a session's lamps", 0.5) for v in ["1.5", "-1", "false"]]])
def test_config_file_with_a_bad_capture_number_is_refused_and_a_good_one_taken(tmp_path, key, value, message, good):
    from dome.daemon import DaemonConfig

    bad = tmp_path / "domed.toml"
    bad.write_text(f"[capture]\n{key} = {value}\n")
    with pytest.raises(ValueError, match=message):
        DaemonConfig.load(bad)
    bad.write_text(f"[capture]\n{key} = {good}\n")
    assert getattr(DaemonConfig.load(bad).policy, key) == (good.strip('"') if isinstance(good, str) else good)


def test_tcp_on_localhost_needs_the_token(tmp_path, stack):
    port = _free_port()
    token = tmp_path / "token"
    token.write_text("a-token-of-twenty-chars\n")
    token.chmod(0o644)             # readable by any local user: refused, before any device is opened
    loose = subprocess.run([sys.executable, "-m", "dome.daemon", "--sim", str(stack.root), "--socket",
                            str(tmp_path / "y.sock"), "--sessions", str(tmp_path / "s2"), "--tcp",
                            f"127.0.0.1:{port}", "--token-file", str(token)], capture_output=True, text=True, timeout=60)
    assert loose.returncode != 0 and "can be read by other users (mode 644)" in loose.stderr
    assert "chmod 600" in loose.stderr and "Traceback" not in loose.stderr
    token.chmod(0o600)
    sock, _, proc = start_domed(tmp_path, stack.root, "--no-fit", "--tcp", f"127.0.0.1:{port}", "--token-file",
                                str(token))
    try:
        url = f"tcp://127.0.0.1:{port}"
        deadline = time.monotonic() + 10
        while True:
            try:
                c = DomeClient(url, token="a-token-of-twenty-chars")
                break
            except (DaemonError, OSError):
                assert time.monotonic() < deadline
                time.sleep(0.1)
        with c:
            assert c.call("status")["state"] == "idle"
        with pytest.raises(DaemonError, match="wrong token"):
            DomeClient(url, token="not-the-token-at-all")
        raw_tcp = socket.create_connection(("127.0.0.1", port), timeout=5)
        raw_tcp.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "status"}\n')
        reply = json.loads(raw_tcp.makefile("rb").readline())
        assert reply["error"]["code"] == -32003 and "authenticate first" in reply["error"]["message"]
        raw_tcp.close()
        env = dict(os.environ, DOME_TOKEN="a-token-of-twenty-chars")
        r = subprocess.run([sys.executable, "-m", "dome.cli", "status", "--socket", url], capture_output=True,
                           text=True, timeout=60, env=env)
        assert r.returncode == 0 and "daemon: idle" in r.stdout, r.stderr
        assert "camera: model domesim simulated camera, " in r.stdout and " settings " in r.stdout, r.stdout
    finally:
        stop_domed(proc)
    bad = subprocess.run([sys.executable, "-m", "dome.daemon", "--sim", str(stack.root), "--socket",
                          str(tmp_path / "x.sock"), "--tcp", "0.0.0.0:7623", "--token-file", str(token)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "localhost only" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "dome.daemon", "--sim", str(stack.root), "--socket",
                          str(tmp_path / "x.sock"), "--tcp", "127.0.0.1:99999", "--token-file", str(token)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "port 1..65535" in bad.stderr and "Traceback" not in bad.stderr


def test_controller_unplugged_mid_session_is_found_again_and_the_session_completes(domed, stack):
    # The simulator stops (its pty vanishes, as /dev/ttyACM0 does when the USB cable is pulled) and comes back a
    # second later behind the same link (as udev's /dev/dome does); the firmware boots afresh.
    sock, sessions, _ = domed
    with DomeClient(str(sock)) as c:
        c.subscribe()
        c.call("session.start", object="replugged")
        pulled, faults = False, []
        for ev in c.events():
            if ev["ev"] == "frame_verified" and ev["done"] >= 10 and not pulled:
                assert c.call("sim.replug", seconds=1.0)["unplugged_s"] == 1.0
                pulled = True
            if ev["ev"] == "fault":
                faults.append(ev["what"])
            if ev["ev"] == "session_finished":
                break
        assert ev["state"] == "done", ev
        assert "controller_lost" in faults
        s = Session.open(sessions / ev["session"])
        assert sorted(s.frames) == list(range(64)) and all(r.ok for r in s.frames.values())
        kinds = [j["ev"] for j in s.read_journal()]
        assert kinds.index("controller_lost") < kinds.index("controller_reconnected")
        # every stored frame is intact and holds its own lamp's image
        report = subprocess.run([sys.executable, "-m", "dome.cli", "verify", str(s.root), "--json"],
                                capture_output=True, text=True)
        assert report.returncode == 0, report.stderr
        assert {r["lamp"] for r in json.loads(report.stdout) if r["status"] == "ok"} == set(range(64))
        truth = [stack.read(i) for i in range(len(stack.images))]
        for k in range(64):  # and no file went to the wrong lamp (a late file once put them all one out)
            got = st.read_image(s.root / s.frames[k].linear)
            assert int(np.argmin([np.abs(got - t).mean() for t in truth])) == stack.lamp_indices.index(k), k
        assert all(c["status"] == "ok" for c in s.check_shots) and len(s.check_shots) >= 4
        with pytest.raises(DaemonError):
            c.call("sim.replug", seconds="soon")


def test_modbus_register_map_start_and_abort_coils(tmp_path, stack):
    from pymodbus.client import ModbusTcpClient

    from dome.daemon import modbus as mb

    port = _free_port()
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit", "--modbus", f"127.0.0.1:{port}")
    c = ModbusTcpClient("127.0.0.1", port=port)
    try:
        deadline = time.monotonic() + 10
        while not c.connect():
            assert time.monotonic() < deadline, "the Modbus server did not come up"
            time.sleep(0.1)
        ir = c.read_input_registers(0, count=mb.N_INPUT).registers
        assert ir[mb.IR_STATE] == 0 and ir[mb.IR_CONTROLLER] == 1 and ir[mb.IR_QUEUE] == 0
        # start with no name: refused with a Modbus exception, nothing queued
        assert c.write_coil(mb.COIL_START, True).isError()
        # name the object, start, watch the frames count up to done
        assert not c.write_registers(mb.HR_NAME, mb.encode_name("plc coin")).isError()
        assert c.read_holding_registers(mb.HR_NAME, count=4).registers[:4] == mb.encode_name("plc coin")[:4]
        assert not c.write_coil(mb.COIL_START, True).isError()
        assert c.read_coils(mb.COIL_START, count=1).bits[0] is False        # coils read back 0
        seen_capturing, deadline = False, time.monotonic() + 120
        while True:
            ir = c.read_input_registers(0, count=mb.N_INPUT).registers
            seen_capturing |= ir[mb.IR_STATE] == mb.STATE_CODES["capturing"] and 0 < ir[mb.IR_FRAMES_DONE] < 64
            if ir[mb.IR_FINISHED] == 1:
                break
            assert time.monotonic() < deadline, ir
            time.sleep(0.05)
        assert seen_capturing and ir[mb.IR_LAST_STATE] == mb.STATE_CODES["done"] and ir[mb.IR_STATE] == 0
        with DomeClient(str(sock)) as api:
            listed = [s for s in api.call("sessions.list") if s["object"] == "plc coin"]
        assert len(listed) == 1 and listed[0]["frames"] == 64
        # the abort coil stops a running session
        assert not c.write_coil(mb.COIL_START, True).isError()
        while c.read_input_registers(0, count=mb.N_INPUT).registers[mb.IR_FRAMES_DONE] < 3:
            time.sleep(0.02)
        assert not c.write_coil(mb.COIL_ABORT, True).isError()
        while c.read_input_registers(0, count=mb.N_INPUT).registers[mb.IR_FINISHED] < 2:
            time.sleep(0.05)
        assert c.read_input_registers(0, count=mb.N_INPUT).registers[mb.IR_LAST_STATE] == mb.STATE_CODES["aborted"]
        hb = c.read_input_registers(mb.IR_HEARTBEAT, count=1).registers[0]
        time.sleep(1.1)
        assert c.read_input_registers(mb.IR_HEARTBEAT, count=1).registers[0] != hb
        assert c.read_input_registers(100, count=1).isError()                # outside the map: an exception
    finally:
        c.close()
        stop_domed(proc)


@pytest.mark.parametrize("text, message", [
    ("[deamon]\nsocket = \"/x\"\n", r"unknown section \[deamon\] \(sections: daemon, sessions"),
    ("[daemon]\nsokcet = \"/x\"\n", r"unknown \[daemon\] key 'sokcet' \(keys: socket, tcp"),
    ("[controller]\nreconnect_s = \"soon\"\n", r"\[controller\] reconnect_s = 'soon': a number"),
    ("[controller]\nboard_id = true\n", r"\[controller\] board_id = True: a whole number"),
    ("[sim]\nfaults = [1]\n", r"\[sim\] faults: a list of strings"),
    ("[daemon]\non_restart = \"later\"\n", r"on_restart = 'later': one of 'hold', 'resume'"),
    ("[capture]\npulse_us = \"long\"\n", r"\[capture\] pulse_us = 'long': int expected"),
    ("[capture]\nverify = 3\n", r"unknown \[capture\] key 'verify'"),
    ("[verify]\nshift_limit_px = \"big\"\n", r"\[verify\] shift_limit_px = 'big': float expected"),
    ("[modbus]\nallow_remote = \"yes\"\n", r"\[modbus\] allow_remote = 'yes': true or false"),
    ("[fit]\nafter_capture = 1\n", r"\[fit\] after_capture = 1: true or false"),
    ("[export]\nformats = [\"lp\", \"gif\"]\n", r"\[export\] formats: 'gif' unknown"),
    ("daemon = 3\n", r"daemon must be a section"),
])
def test_the_config_schema_refuses_unknown_keys_and_wrong_types_by_name(tmp_path, text, message):
    from dome.daemon import DaemonConfig

    bad = tmp_path / "domed.toml"
    bad.write_text(text)
    with pytest.raises(ValueError, match=message):
        DaemonConfig.load(bad)


def test_the_config_schema_takes_every_documented_kind_of_value(tmp_path):
    from dome.daemon import DaemonConfig

    good = tmp_path / "domed.toml"
    good.write_text('[daemon]\ntcp = ""\non_restart = "resume"\n[controller]\nreconnect_s = 5\nboard_id = 3\n'
                    '[capture]\nrelease_ms = 30\ncamera_cycle_s = 0.7\n[verify]\nfiducial_box = [1, 2, 30, 40]\n'
                    'shift_limit_px = 1\n[sim]\nfaults = ["misfire:lamp=3"]\n')
    cfg = DaemonConfig.load(good)
    assert cfg.tcp is None and cfg.on_restart == "resume" and cfg.reconnect_s == 5.0 and cfg.controller_board_id == 3
    assert cfg.policy.release_ms == 30 and cfg.policy.camera_cycle_s == 0.7
    assert cfg.policy.verify.fiducial_box == (1, 2, 30, 40) and cfg.policy.verify.shift_limit_px == 1.0
    assert cfg.sim_faults == ["misfire:lamp=3"]


@pytest.mark.parametrize("item", ["item9", "item12"])
def test_example_unattended_script_completes_on_the_real_captures(tmp_path, item):
    """Replaying the real coin (its overhead lamps clip 10-14 % of the frame) and the real face through domed, the
    unattended queue completes every session: a clipped frame is bracketed at a shorter pulse (hdr "auto"), never
    a stop."""
    from dome import paths

    sock, sessions, proc = start_domed(tmp_path, paths.realrti_stacks() / item, "--no-fit")
    try:
        objects = tmp_path / "objects.txt"
        objects.write_text(f"{item} a\n{item} b\n")
        r = subprocess.run([sys.executable, "examples/unattended.py", str(objects), "--socket", str(sock)],
                           capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
        assert r.returncode == 0 and r.stdout.strip().endswith("2/2 sessions done"), r.stdout + r.stderr
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    for s in Session.every(sessions):
        assert s.state == "done" and all(rec.ok for rec in s.frames.values())
        assert sorted(s.ambient) == ["end", "start"] and s.manifest["ambient_share"] < 0.01   # (a dark room)
        if item == "item9":
            assert 46 in s.brackets and 46 not in [c["lamp"] for c in s.manifest.get("clipped_frames", [])]
            assert st.open_stack(s.root).images[s.manifest["lamps"].index(46)].file == "hdr/lamp46.exr"
