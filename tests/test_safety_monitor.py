"""The simulator's safety monitor catches what it promises to catch (shown with a deliberately unsafe program)."""
import time

from dome import paths
from dome.sim import DomeSim


def test_monitor_flags_every_kind_of_violation():
    unsafe = paths.domesim_bin().parent / "unsafe.elf"
    with DomeSim(elf=unsafe) as sim:
        time.sleep(0.3)
        sim.command("interlock 0")
        time.sleep(0.5)
        rc = sim.stop()
        what = " | ".join(v["what"] for v in sim.violations())
    assert rc == 4  # domesim's exit status for "safety violations seen"
    assert "output lasted" in what            # longer than the maximum pulse
    assert "re-fired after" in what           # faster than the minimum re-fire interval
    assert "outside a sequence" in what       # with no sequence running and no test fire
    assert "2 lamps lit at once" in what
    assert "while the interlock is open" in what
    assert "modelling light on (100 %) during exposure 0" in what
    assert "modelling light on (100 %) while a lamp is lit" in what


def test_monitor_takes_resent_events_as_history_not_news():
    """The controller resends unacknowledged events every 100 ms: a resent BOOT arriving just as a sequence runs
    must not read as "no sequence" (a false alarm CI once hit with serial noise), and an old STATE(RUNNING) resent
    after DONE must not read as a sequence running again (a missed violation)."""
    replay = paths.domesim_bin().parent / "resend.elf"
    with DomeSim(elf=replay) as sim:
        time.sleep(0.6)
        rc = sim.stop()
        lit = [e["lamp"] for e in sim.trace() if e["ev"] == "lamp_on"]
        what = [v["what"] for v in sim.violations()]
    assert lit == [1, 2, 3]  # the program ran to its end
    assert what == ["lamp 3 lit outside a sequence and not by a test fire"]
    assert rc == 4
