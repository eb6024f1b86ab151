"""Where the built artefacts are: the firmware image and the simulator (overridable by environment)."""
import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def firmware_elf() -> Path:
    return Path(os.environ.get("DOME_FIRMWARE_ELF", REPO / "firmware" / "build" / "dome.elf"))


def domesim_bin() -> Path:
    return Path(os.environ.get("DOME_SIM_BIN", REPO / "build" / "hw-sim" / "domesim"))


def realrti_stacks() -> Path:
    """The two real dome captures (test data, read from ../shared beside the checkout, never copied here)."""
    return Path(os.environ.get("DOME_REALRTI", REPO.parent / "shared" / "stacks" / "realrti"))


def relight_tools() -> Path:
    """cnr-isti-vclab/relight's own tools (relight-cli, relight-normals, domeprobe), built from its source, beside the
    checkout in ../shared: the consumers the exports are tested with."""
    return Path(os.environ.get("DOME_RELIGHT_TOOLS", REPO.parent / "shared" / "tools" / "relight"))
