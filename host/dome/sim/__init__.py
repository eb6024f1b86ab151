"""The simulated dome (hw-sim/): the real firmware in simavr, driven from Python."""

from .harness import DomeSim, SimError

__all__ = ["DomeSim", "SimError"]
