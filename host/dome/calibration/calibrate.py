"""Lamp-centroid calibration from a capture of chrome spheres: find the spheres, find every lamp's highlight on
every sphere, intersect the reflected rays per lamp, and compare with the nominal (or previous) positions."""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import stack as st
from .highlights import highlight, reflected_ray
from .solve import SHELL_SIGMA_MM, LampError, solve_lamp
from .spheres import Sphere, find_spheres

SCHEMA = "dome-calibration/1"
MONO = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


@dataclass
class LampResult:
    lamp: int
    ok: bool
    position_mm: list | None = None
    direction: list | None = None
    bound95_mm: float | None = None
    residual_mm: float | None = None
    rays_used: int = 0
    change_mm: float | None = None        # against the nominal or previous position
    message: str = ""


@dataclass
class Calibration:
    id: str
    date: str
    camera: dict
    method: dict
    spheres: list
    lamps: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"schema": SCHEMA, "id": self.id, "date": self.date, "camera": self.camera, "method": self.method,
                "spheres": self.spheres, "lamps": [vars(x) for x in self.lamps]}


def calibrate(source, sphere_radius_mm: float, *, spheres: int | None = None, lamps: list[int] | None = None,
              reference: dict | None = None, shell_radius_mm: float | None = None,
              shell_sigma_mm: float = SHELL_SIGMA_MM, tolerance_mm: float = 3.0, progress=None) -> Calibration:
    """Calibrate the lamps of `lamps` (default all) from the capture `source` (a stack folder or Stack).

    reference: {lamp: position} to compare with (nominal, or the previous calibration). shell_radius_mm: the dome
    radius for the shell prior (default: the median distance of the reference positions from the origin), known to
    +-2 mm (a uniform +-2 mm has a standard deviation of 2/sqrt(3) = 1.15 mm: the prior's sigma)."""
    stack = source if isinstance(source, st.Stack) else st.open_stack(source)
    cam = stack.camera
    if not cam or "fx" not in cam:
        raise ValueError(f"{stack.root}: no camera model in the stack: calibration needs the camera's intrinsics "
                         "and position (stack.json 'camera', see docs/stack-format.md)")
    imgs = []
    for i in range(len(stack.images)):
        imgs.append((stack.read(i) * MONO).sum(axis=2))
    imgs = np.stack(imgs)
    found = find_spheres(imgs.mean(axis=0), cam, sphere_radius_mm, expected=spheres)
    if reference is None:
        reference = {im.lamp: stack.lamp(im.lamp).position_mm for im in stack.images
                     if stack.lamp(im.lamp).position_mm is not None}
    if shell_radius_mm is None and reference:
        shell_radius_mm = float(np.median([np.linalg.norm(p) for p in reference.values()]))
    wanted = lamps if lamps is not None else stack.lamp_indices
    results = []
    for j, lamp in enumerate(wanted):
        if lamp not in stack.lamp_indices:
            results.append(LampResult(lamp, False, message=f"lamp {lamp}: no image in the capture"))
            continue
        img = imgs[stack.lamp_indices.index(lamp)]
        P, D, missing = [], [], []
        for s in found:
            h = highlight(img, s)
            ray = reflected_ray(cam, s, *h) if h else None
            if ray is None:
                missing.append(s.index)
                continue
            P.append(ray[0])
            D.append(ray[1])
        try:
            sol = solve_lamp(np.array(P).reshape(-1, 3), np.array(D).reshape(-1, 3), shell_radius_mm, shell_sigma_mm,
                             start=reference.get(lamp))
        except LampError as exc:
            why = ("no highlight on any sphere — did the lamp fire?" if not P else str(exc))
            results.append(LampResult(lamp, False, message=f"lamp {lamp}: {why}"))
            continue
        pos = sol.position_mm
        ref = reference.get(lamp)
        change = float(np.linalg.norm(pos - ref)) if ref is not None else None
        msg = ""
        if missing:
            msg = f"no highlight on sphere(s) {', '.join(map(str, missing))}"
        if change is not None and change > tolerance_mm:
            msg = (msg + "; " if msg else "") + f"moved {change:.1f} mm from the reference"
        results.append(LampResult(lamp, True, pos.round(4).tolist(), (pos / np.linalg.norm(pos)).round(6).tolist(),
                                  round(sol.bound95_mm, 4), round(sol.residual_mm, 4), sol.rays_used,
                                  None if change is None else round(change, 4), msg))
        if progress:
            progress(j + 1, len(wanted))
    date = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    method = {"spheres": len(found), "sphere_radius_mm": sphere_radius_mm, "shell_radius_mm": shell_radius_mm,
              "shell_sigma_mm": shell_sigma_mm, "tolerance_mm": tolerance_mm, "capture": str(stack.root),
              "depth": "spheres rest on the baseplate (z = radius); limb depth kept as a check"}
    digest = hashlib.sha256(json.dumps([vars(r) for r in results], sort_keys=True).encode()).hexdigest()[:8]
    return Calibration(id=f"cal-{time.strftime('%Y%m%d-%H%M%S')}-{digest}", date=date, camera=cam, method=method,
                       spheres=[_sphere_dict(s, cam) for s in found], lamps=results)


def _sphere_dict(s: Sphere, cam: dict) -> dict:
    """A found sphere for the file; depth_check_mm: the limb's own depth minus the plane prior's (a tilted or
    lifted ball, or a wrong diameter, shows here)."""
    prior = float(np.linalg.norm(s.centre_mm - np.asarray(cam["position_mm"], dtype=float)))
    return {"index": s.index, "centre_px": [round(v, 3) for v in s.centre_px], "radius_px": round(s.radius_px, 3),
            "centre_mm": np.round(s.centre_mm, 3).tolist(), "limb_rms_px": round(s.limb_rms_px, 4),
            "depth_check_mm": round(s.depth_from_limb_mm - prior, 3)}


def merge(previous: dict, new: Calibration) -> Calibration:
    """After servicing: the re-measured lamps from `new`, every other lamp kept from `previous`; history kept."""
    measured = {r.lamp: r for r in new.lamps}
    kept = [LampResult(**{k: v for k, v in x.items()}) for x in previous["lamps"] if x["lamp"] not in measured]
    new.lamps = sorted(kept + list(measured.values()), key=lambda r: r.lamp)
    new.method = dict(new.method, partial=sorted(measured), previous=previous["id"],
                      history=previous.get("method", {}).get("history", []) + [previous["id"]])
    return new


def write_calibration(cal: Calibration, path: Path) -> Path:
    """The calibration file (atomically) and its .lp export beside it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        json.dump(cal.as_dict(), f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    lp = path.with_suffix(".lp")
    good = [r for r in cal.lamps if r.ok]
    text = f"{len(good)}\n" + "".join(f"lamp{r.lamp:02d} {r.direction[0]:.6f} {r.direction[1]:.6f} "
                                      f"{r.direction[2]:.6f}\n" for r in good)
    lp.with_name(lp.name + ".tmp").write_text(text)
    os.replace(lp.with_name(lp.name + ".tmp"), lp)
    return path


def load_calibration(path: Path) -> dict:
    d = json.loads(Path(path).read_text())
    if d.get("schema") != SCHEMA:
        raise ValueError(f"{path}: schema {d.get('schema')!r}, this software reads {SCHEMA!r}")
    return d
