"""`dome sim` as a separate process: another process attaches to its controller pty and its camera endpoint."""
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from dome.camera.simulated import SOURCE_FULL
import serial

from dome import paths
from dome.camera.simulated import attach
from dome.controller import Controller
from dome.ports import BAUD
from dome.protocol import Link
from dome.stack import open_stack, read_image

ITEM9 = paths.realrti_stacks() / "item9"


def test_dome_sim_process_serves_controller_and_camera(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "dome.cli", "sim", "--stack", str(ITEM9), "--workdir",
                             str(tmp_path / "sim")], stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        lines = {}
        while "trace" not in lines:
            line = proc.stdout.readline()
            assert line, "dome sim ended early"
            key, _, value = line.partition(": ")
            lines[key] = value.strip()
        port = lines["controller"].split()[0]
        endpoint = lines["camera"].split()[0].removeprefix("sim:")
        stack = open_stack(ITEM9)
        ser = serial.Serial(port, BAUD, timeout=0.05)
        with Link(ser) as link, attach(endpoint, read_noise=0, full_well_e=0) as cam:
            ctl = Controller(link)
            seq = ctl.load(ctl.plan([7, 8, 9]), trigger="HOST")
            got = []

            def on_frame(r):
                ev = cam.wait_for_event(timeout=5)
                (tmp_path / ev.name).write_bytes(cam.download(ev.folder, ev.name))
                got.append((r.lamp, read_image(tmp_path / ev.name)))
                return "advance"

            out = ctl.run(seq, on_frame=on_frame, on_armed=lambda f: cam.trigger(), timeout_s=10)
        ser.close()
        assert out.state == "DONE"
        for lamp, img in got:
            ref = stack.read(lamp)
            ref = np.where(ref >= SOURCE_FULL, np.float32(1.0), ref)     # (clipped when recorded: full scale)
            # The stack's frame, up to the flash's energy: the trigger's few-µs jitter on a 500 µs pulse (the
            # simulated IGBT flash) scales it by a few 0.1 % on a loaded machine; beyond that scale, to the bit.
            lit = ref < 1.0
            scale = float((img[lit] * ref[lit]).sum() / (ref[lit] ** 2).sum())
            assert abs(scale - 1.0) < 0.005, scale
            assert np.abs(img[lit] - np.float32(scale) * ref[lit]).max() <= 2 / 65535 + 1e-6
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            # (its own stop gives the simulator 10 s to quit before it kills it: on a loaded machine that wait is used)
            assert proc.wait(timeout=30) == 0
        finally:
            if proc.poll() is None:          # hung: not left running (with its simulator) to load every later test
                os.killpg(proc.pid, signal.SIGKILL)


def test_dome_sim_refuses_bad_fault_and_stack(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dome.cli", "sim", "--fault", "melt:frame=1"], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode != 0 and "unknown fault 'melt'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "dome.cli", "sim", "--stack", str(tmp_path)], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode != 0 and "no .lp file" in r.stderr


def test_dome_synth_writes_a_stack(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dome.cli", "synth", str(tmp_path / "s"), "--size", "48x36",
                        "--no-noise"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = open_stack(tmp_path / "s")
    assert len(s.images) == 64 and s.shape() == (36, 48) and "normals" in s.truth


def test_every_subcommand_has_help_and_the_controller_ones_answer_on_the_simulator(dome, capsys):
    """`dome controller status` once ran the daemon's status (a second cmd_status shadowed the first). The help is
    asked of the CLI's own main in this process (the controller commands below run it as the program)."""
    from dome.cli import build_parser, main

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name in sub.choices:
        with pytest.raises(SystemExit) as exit_:
            main([name, "--help"])
        out, err = capsys.readouterr()
        assert exit_.value.code == 0 and "usage: dome " + name in out, (name, err)
    sim, link = dome
    link.close()             # (the CLI opens the controller itself)
    for action, expect in (("identify", "fw_major"), ("status", "state"), ("settings", "MIN_REFIRE_MS")):
        r = subprocess.run([sys.executable, "-m", "dome.cli", "controller", "--port", sim.port, action, *(
            ["--json"] if action != "settings" else [])], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and expect in r.stdout, (action, r.stdout, r.stderr)
