"""The host's GPIO lines (gpiod): a clear message where there is no GPIO chip (as on this machine), and, behind the
same interface (no chip can run here), the interlock check before a session and the reset line pulsed when the
controller stays silent — in a daemon on the simulated dome."""
import subprocess
import sys
import threading
import time

import pytest

from dome.client import DomeClient
from dome.daemon import Daemon, DaemonConfig
from dome.gpio import GpioConfig, GpioError, GpiodLines, HostLines
from dome.sim import synth


def test_no_gpio_chip_is_a_clear_message():
    with pytest.raises(GpioError, match="no GPIO chip at /dev/gpiochip97.*Remove \\[gpio\\]"):
        GpiodLines(GpioConfig(chip="/dev/gpiochip97", interlock_line=4))
    with pytest.raises(ValueError, match="neither interlock_line nor reset_line"):
        GpioConfig.from_dict({"chip": "/dev/gpiochip0"})
    with pytest.raises(ValueError, match="unknown"):
        GpioConfig.from_dict({"interlock_line": 3, "door": 1})


def test_domed_with_gpio_lines_on_a_computer_without_them_says_so(tmp_path):
    conf = tmp_path / "domed.toml"
    conf.write_text('[gpio]\nchip = "/dev/gpiochip97"\ninterlock_line = 17\n')
    stack = synth.generate(tmp_path / "stack", synth.Scene(camera=synth.CameraModel(80, 60)))
    r = subprocess.run([sys.executable, "-m", "dome.daemon", "--config", str(conf), "--sim", str(stack.root),
                        "--socket", str(tmp_path / "s.sock"), "--sessions", str(tmp_path / "sessions"),
                        "--calibrations", str(tmp_path / "cal")], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "[gpio]: no GPIO chip at /dev/gpiochip97" in r.stderr


class Lines(HostLines):
    """Host lines without a chip: a door switch the test opens and closes, and a reset line wired (in effect) to
    the simulated controller."""

    def __init__(self):
        self.closed, self.pulses, self.sim = True, 0, None

    def dome_closed(self):
        return self.closed

    def reset_controller(self):
        self.pulses += 1
        if self.sim.returncode is not None:        # the board comes back only because it was reset
            self.sim.returncode, self.sim._tail = None, None
            self.sim.start()
        return True

    def describe(self):
        return {"interlock_line": 17, "reset_line": 27}


def test_interlock_line_gates_sessions_and_the_reset_line_revives_a_silent_controller(tmp_path):
    stack = synth.generate(tmp_path / "stack", synth.Scene(camera=synth.CameraModel(80, 60)))
    cfg = DaemonConfig(socket=str(tmp_path / "d.sock"), sessions_dir=str(tmp_path / "sessions"),
                       calibrations_dir=str(tmp_path / "cal"), controller_port="sim", sim_stack=str(stack.root),
                       fit_after_capture=False)
    d = Daemon(cfg)
    lines = d.devices.lines = Lines()
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 20
        while not (tmp_path / "d.sock").exists():
            assert t.is_alive() and time.monotonic() < deadline
            time.sleep(0.05)
        lines.sim = d.devices.sim
        with DomeClient(str(tmp_path / "d.sock")) as c:
            assert c.call("status")["host_lines"] == {"interlock_line": 17, "reset_line": 27, "dome_closed": True}
            c.subscribe()
            lines.closed = False
            c.call("session.start", object="door open", lamps=[0, 1, 2])
            for ev in c.events():
                if ev["ev"] == "fault" and ev["what"] == "job_failed":
                    break
            assert "the dome is open (host interlock, GPIO line 17)" in ev["reason"]
            lines.closed = True
            c.call("session.start", object="door shut", lamps=[0, 1, 2])
            for ev in c.events():
                if ev["ev"] == "session_finished":
                    break
            assert ev["state"] == "done"
        # The controller goes silent (its port gone, as a wedged board's is): the reconnect pulses the reset line.
        d.devices.sim.stop()
        time.sleep(0.3)
        link = d.devices.reconnect(timeout=3.0)
        assert lines.pulses == 1 and link.call("STATUS")["state"] is not None
    finally:
        d.stop()
        t.join(timeout=20)
