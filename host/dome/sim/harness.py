"""Start and steer domesim, the simulated dome: the unmodified firmware .elf in simavr behind a real pty."""
from __future__ import annotations

import os
import subprocess
import tempfile
import time
from pathlib import Path

from .. import paths
from ..atomic import atomic_write_json
from . import faults as fault_specs
from ..simtrace import TraceTail


class SimError(RuntimeError):
    pass


class DomeSim:
    """One running simulated dome. Use as a context manager; `port` is the pty to open with pyserial.

    Options map to domesim's flags: camera ("fast"/"dslr"), time_scale, noise (byte error rate), seed,
    dead_lamps, interlock_open, min_refire_ms (the safety monitor's threshold).
    """

    def __init__(self, *, camera: str = "fast", time_scale: float = 1.0, noise: float = 0.0, seed: int = 1,
                 dead_lamps=(), interlock_open: bool = False, min_refire_ms: int = 100, faults=(),
                 flash_delay_us: int = 20, flash_us: int = 3000, flash_tau_us: int = 400, flash_ref_us: int = 503,
                 workdir: str | Path | None = None, elf: str | Path | None = None, stack: str | Path | None = None):
        # DOMESIM_KEEP=DIR keeps every run's trace and log under DIR (for looking into a failed test).
        keep = os.environ.get("DOMESIM_KEEP")
        if keep and not workdir:
            Path(keep).mkdir(parents=True, exist_ok=True)
            workdir = tempfile.mkdtemp(prefix="domesim-", dir=keep)
        self._tmp = None if workdir else tempfile.TemporaryDirectory(prefix="domesim-")
        self.workdir = Path(workdir or self._tmp.name)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.trace_path = self.workdir / "trace.jsonl"
        self.link_path = self.workdir / "controller.pty"
        self.control_path = self.workdir / "control"
        self.camera_notify_path = self.workdir / "camera-notify"  # domesim wakes the simulated camera through it
        self.stack = str(Path(stack).resolve()) if stack else None
        elf = Path(elf or paths.firmware_elf())
        binary = paths.domesim_bin()
        for p, how in ((elf, "make firmware"), (binary, "make sim")):
            if not p.exists():
                raise SimError(f"{p} is missing: build it with `{how}`")
        self.argv = [str(binary), "--elf", str(elf), "--pty-link", str(self.link_path), "--trace",
                     str(self.trace_path), "--time-scale", str(time_scale), "--camera", camera,
                     "--noise", str(noise), "--seed", str(seed), "--min-refire-ms", str(min_refire_ms),
                     "--control", str(self.control_path), "--camera-notify", str(self.camera_notify_path),
                     "--flash-delay-us", str(flash_delay_us),
                     "--flash-us", str(flash_us), "--flash-tau-us", str(flash_tau_us),
                     "--flash-ref-us", str(flash_ref_us)]
        self.argv += [a for k in dead_lamps for a in ("--dead-lamp", str(k))]
        self.camera = camera
        # Harness faults go to domesim; the camera's (drift, unplug) are for SimulatedCamera (camera_faults).
        harness_faults, cam = fault_specs.split(faults)
        self.drift, self.unplug, self.late_file, self.room_light = cam.drift, cam.unplug, cam.late_file, cam.room_light
        self.argv += [a for f in harness_faults for a in ("--fault", f)]
        if interlock_open:
            self.argv.append("--interlock-open")
        self.proc: subprocess.Popen | None = None
        self._tail = None
        self.port: str | None = None
        self.returncode: int | None = None
        self.stderr = ""

    def replug(self, seconds: float = 1.0) -> "DomeSim":
        """The controller's USB cable pulled for `seconds` and plugged back in: the simulator stops (the pty
        vanishes, as /dev/ttyACM0 does), then starts afresh behind the same link (as udev's /dev/dome comes back);
        the firmware boots again with a power-on reset."""
        self.stop()
        time.sleep(seconds)
        self.returncode = None
        self._tail = None
        return self.start()

    def start(self) -> "DomeSim":
        for fifo in (self.control_path, self.camera_notify_path):
            if not fifo.exists():
                os.mkfifo(fifo)
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=open(self.workdir / "domesim.log", "w"), text=True)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            if line.startswith("pty "):
                self.port = str(self.link_path)
            if line.strip() == "ready":
                self._write_endpoint()
                return self
        self.stop()
        raise SimError(f"domesim did not start: {self.stderr.strip()}")

    @property
    def endpoint(self) -> Path:
        """The folder another process attaches to (sim.json describes the controller pty and the camera)."""
        return self.workdir

    def _write_endpoint(self):
        desc = {"pty": str(self.link_path), "trace": str(self.trace_path), "control": str(self.control_path),
                "camera_notify": str(self.camera_notify_path),
                "camera": self.camera, "stack": self.stack,
                "drift": vars(self.drift) if self.drift else None,
                "unplug": vars(self.unplug) if self.unplug else None, "late_file": self.late_file,
                "room_light": vars(self.room_light) if self.room_light else None,
                "pid": self.proc.pid}
        atomic_write_json(self.workdir / "sim.json", desc)

    def simulated_camera(self, stack, **options):
        """A SimulatedCamera on this dome replaying `stack`, with this dome's drift, unplug and late-file faults."""
        from ..camera.simulated import SimulatedCamera

        return SimulatedCamera(self.trace_path, lambda: self.command("trigger"), stack, profile=self.camera,
                               drift=self.drift, unplug=self.unplug, late_file=self.late_file,
                               notify_path=self.camera_notify_path, **{"room_light": self.room_light, **options})

    def command(self, text: str, timeout: float = 5.0):
        """Steer the simulation: interlock 0|1, camera-busy 0|1, dead K, alive K, trigger, noise RATE.

        Returns once the simulator has applied it (its trace shows the command), so what the test does next
        happens after it in simulated time too.
        """
        before = sum(e["ev"] == "command" for e in self.trace())
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()
        deadline = time.monotonic() + timeout
        while sum(e["ev"] == "command" for e in self.trace()) <= before:
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise SimError(f"domesim did not take the command {text!r}")
            time.sleep(0.002)

    def stop(self) -> int:
        if self.proc and self.returncode is None:
            try:
                self.proc.stdin.write("quit\n")
                self.proc.stdin.close()
            except (BrokenPipeError, ValueError):
                pass
            try:
                self.returncode = self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.returncode = self.proc.wait()
            self.stderr = (self.workdir / "domesim.log").read_text()
            # The port goes with the board, as /dev/ttyACM0 does: the link left behind would lead to whichever
            # pty the system hands out next under the same number (another simulator's).
            if self.link_path.is_symlink():
                self.link_path.unlink()
        return self.returncode

    def trace(self) -> list[dict]:
        """Every trace line so far: lamp_on/off, flash_on/off, xsync, release, exposure, violation, end.
        Read incrementally: each call parses only what was written since the last."""
        if self._tail is None:
            self._tail, self._events = TraceTail(self.trace_path), []
        self._events.extend(self._tail.new_events())
        return self._events

    def wait_camera_ready(self, shots: int, timeout: float = 5.0):
        """Block until the simulated camera has finished `shots` exposures and is ready again."""
        deadline = time.monotonic() + timeout
        while sum(e["ev"] == "camera_ready" for e in self.trace()) < shots:
            if time.monotonic() > deadline:
                raise SimError(f"the simulated camera did not finish shot {shots} within {timeout} s")
            time.sleep(0.005)

    def wait_camera_idle(self, timeout: float = 5.0):
        """Block until the simulated camera is neither exposing nor transferring (its last trigger is done)."""
        deadline = time.monotonic() + timeout
        while True:
            states = [e["ev"] for e in self.trace() if e["ev"] in ("trigger", "camera_ready", "release_ignored")]
            if not states or states[-1] != "trigger":
                return
            if time.monotonic() > deadline:
                raise SimError(f"the simulated camera was still busy after {timeout} s")
            time.sleep(0.005)

    def exposures(self) -> list[dict]:
        """One record per exposure: shot, t_open_us, open_us, lamps {lamp: fraction of its flash inside}."""
        return [e for e in self.trace() if e["ev"] == "exposure"]

    def violations(self) -> list[dict]:
        return [e for e in self.trace() if e["ev"] == "violation"]

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
        if self._tmp:
            self._tmp.cleanup()
