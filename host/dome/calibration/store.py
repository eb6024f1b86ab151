"""The daemon's calibration folder: every calibration version kept as `<id>.json` (with its `.lp`, `.dome` and
`.html` beside it) and a pointer file `active` naming the one in force, replaced atomically — so switching
calibrations is one rename and the history is never overwritten."""
from __future__ import annotations

from pathlib import Path

from ..atomic import atomic_write_bytes
from .calibrate import Calibration, load_calibration, write_calibration


class CalibrationStore:
    def __init__(self, folder: str | Path):
        self.folder = Path(folder)

    def path(self, cal_id: str) -> Path:
        if not isinstance(cal_id, str) or "/" in cal_id or cal_id.startswith(".") or not cal_id:
            raise ValueError(f"{cal_id!r} is not a calibration id")
        return self.folder / f"{cal_id}.json"

    def save(self, cal: Calibration) -> Path:
        self.folder.mkdir(parents=True, exist_ok=True)
        return write_calibration(cal, self.path(cal.id))

    def activate(self, cal_id: str) -> Path:
        path = self.path(cal_id)
        load_calibration(path)                       # refuse to point at something unreadable
        atomic_write_bytes(self.folder / "active", (path.name + "\n").encode())
        return path

    def active_path(self) -> Path | None:
        ptr = self.folder / "active"
        if not ptr.exists():
            return None
        return self.folder / ptr.read_text().strip()

    def versions(self) -> list[dict]:
        """Every stored calibration, oldest first: id, date, lamps calibrated, spheres, outputs measured."""
        out = []
        for p in sorted(self.folder.glob("cal-*.json")):
            try:
                d = load_calibration(p)
            except ValueError:
                continue
            out.append(summary(d, p))
        return sorted(out, key=lambda v: v["date"])


def summary(d: dict, path: Path | None = None) -> dict:
    good = [r for r in d["lamps"] if r["ok"]]
    m = d.get("method", {})
    return {"id": d["id"], "date": d["date"], "file": str(path) if path else None, "lamps": len(good),
            "failed": [r["lamp"] for r in d["lamps"] if not r["ok"]], "spheres": m.get("spheres"),
            "outputs": sum(1 for r in good if r.get("gain")), "previous": m.get("previous"),
            "partial": m.get("partial"), "report": str(Path(path).with_suffix(".html")) if path else None}
