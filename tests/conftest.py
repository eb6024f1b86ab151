"""Fixtures for end-to-end tests through the simulated dome (hw-sim/): the real firmware in simavr, a real pty,
pyserial. Every run is checked by the simulator's safety monitor: a violation fails the test. Every event published
must be declared in host/dome/events.toml (DOME_STRICT_EVENTS, inherited by the daemons the tests start)."""
import contextlib
import os

import pytest
import serial

from dome.protocol import Link
from dome.ports import BAUD
from dome.sim import DomeSim

os.environ["DOME_STRICT_EVENTS"] = "1"


@contextlib.contextmanager
def running_dome(**options):
    with DomeSim(**options) as sim:
        port = serial.Serial(sim.port, BAUD, timeout=0.05)
        link = Link(port)
        try:
            link.open()
            yield sim, link
        finally:
            link.close()
            port.close()
            rc = sim.stop()
            violations = sim.violations()
            assert not violations, f"safety monitor: {violations}"
            assert rc == 0, f"domesim exited {rc}: {sim.stderr}"


@pytest.fixture
def dome():
    with running_dome() as pair:
        yield pair


@pytest.fixture
def dome_factory():
    return running_dome


@pytest.fixture
def domed(tmp_path, stack):
    """domed --sim replaying the test module's `stack` fixture, without fitting: (socket, sessions folder,
    process); at the end it must stop cleanly (it never crashed on the way)."""
    from domed_proc import start_domed, stop_domed

    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit")
    yield sock, sessions, proc
    stop_domed(proc)
