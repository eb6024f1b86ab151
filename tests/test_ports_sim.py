"""Finding the controller by USB id plus the identity handshake, and opening it again after its port vanished:
the firmware in the simulator behind a real pty. This machine has no USB serial device, so the USB descriptions
are pyserial's own ListPortInfo records pointing at real ptys (one with the controller, one with nothing)."""
import os
import time

import pytest
from serial.tools.list_ports_common import ListPortInfo

from dome.ports import PortError, PortSpec, open_controller, reopen
from dome.protocol import PortLost
from dome.sim import DomeSim


def _usb(device, vid, pid, serial_number=None):
    info = ListPortInfo(device, skip_link_detection=True)
    info.vid, info.pid, info.serial_number, info.description = vid, pid, serial_number, "test port"
    return info


@pytest.fixture
def silent_pty():
    """A real pty with nobody on the other side: a USB serial device that is not a dome controller."""
    master, slave = os.openpty()
    yield os.ttyname(slave)
    os.close(slave)
    os.close(master)


def test_port_specs_parse_and_refuse_plainly():
    assert PortSpec.parse("/dev/dome").path == "/dev/dome"
    s = PortSpec.parse("usb:2341:0042:ABC", board_id=7)
    assert (s.vid, s.pid, s.serial, s.board_id) == (0x2341, 0x42, "ABC", 7)
    assert PortSpec.parse("usb").vid is None
    for bad in ("usb:2341", "usb:zz:0042", ""):
        with pytest.raises(PortError):
            PortSpec.parse(bad)


def test_the_controller_is_found_by_usb_id_and_identity_among_other_ports(tmp_path, silent_pty):
    with DomeSim(workdir=tmp_path / "sim") as sim:
        ports = [_usb("/dev/ttyUSB9", 0x0403, 0x6015),          # another vendor's device: not a candidate
                 _usb(silent_pty, 0x2341, 0x0042, "A1"),          # a Mega that is not a dome: does not answer
                 _usb(sim.port, 0x2341, 0x0042, "B2")]            # the dome
        link, ident, dev = open_controller(PortSpec.parse("usb:2341:0042"), comports=lambda: ports)
        try:
            assert dev == sim.port and ident["lamp_count"] == 64
            assert link.call("STATUS")["state"] is not None
        finally:
            link.close()
            link.port.close()
        # "usb" alone tries the known boards; the serial number narrows it down
        link, _, dev = open_controller(PortSpec.parse("usb:2341:0042:B2"), comports=lambda: ports)
        link.close()
        link.port.close()
        assert dev == sim.port
        # the wrong board id: found, answered, refused by name
        with pytest.raises(PortError, match="board id"):
            open_controller(PortSpec.parse("usb", board_id=ident["board_id"] + 1), comports=lambda: ports)


def test_no_matching_device_says_what_is_there(silent_pty):
    ports = [_usb("/dev/ttyUSB9", 0x0403, 0x6015)]
    with pytest.raises(PortError, match="plugged in and powered.*ttyUSB9"):
        open_controller(PortSpec.parse("usb:2341:0042"), comports=lambda: ports)
    with pytest.raises(PortError, match="no dome controller answered"):
        open_controller(PortSpec.parse("usb:2341:0042"), comports=lambda: [_usb(silent_pty, 0x2341, 0x0042)])


def test_a_vanished_port_is_reported_and_opened_again_when_it_returns(tmp_path):
    sim = DomeSim(workdir=tmp_path / "sim").start()
    try:
        spec = PortSpec.parse(sim.port)
        link, ident, _ = open_controller(spec)
        sim.stop()                                   # the cable is pulled: the pty vanishes
        deadline = time.monotonic() + 5
        while not link.closed and time.monotonic() < deadline:
            time.sleep(0.02)
        assert link.closed and link.lost
        with pytest.raises(PortLost, match="went away"):
            link.call("STATUS")
        link.port.close()
        with pytest.raises(PortError, match="did not come back"):
            reopen(spec, timeout=0.5, interval=0.1)
        sim.returncode = None
        sim.start()                                  # plugged back in: the firmware boots again
        link2, ident2, _ = reopen(spec, timeout=10)
        try:
            assert link2 is not link and ident2["lamp_count"] == ident["lamp_count"]
            assert link2.call("STATUS")["state"] is not None
        finally:
            link2.close()
            link2.port.close()
    finally:
        sim.stop()
