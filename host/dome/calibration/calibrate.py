"""Lamp-centroid calibration from a capture of chrome spheres: find the spheres, find every lamp's highlight on
every sphere, intersect the reflected rays per lamp, and compare with the nominal (or previous) positions."""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import stack as st
from ..atomic import atomic_write_bytes, atomic_write_json, read_versioned_json
from ..colour import REC709_LUMA
from ..lightfiles import dome_json, lp_text
from ..optics import pixel_rays
from .adjust import Adjusted, Sighting, refine_centres
from .highlights import Glint, highlight, predicted_glint, reflected_ray
from .solve import SHELL_SIGMA_MM, LampError, solve_lamp
from .spheres import Sphere, find_spheres

SCHEMA = "dome-calibration/1"
MONO = np.array(REC709_LUMA, dtype=np.float32)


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
    gain: list | None = None              # relative (R, G, B) output (white target); None: not measured
    intensity: float | None = None        # luminance of gain
    colour: list | None = None            # white-balance factors (gain / intensity)
    grid: list | None = None              # beam falloff over the target (rows x cols), 1 in the middle


@dataclass
class Calibration:
    id: str
    date: str
    camera: dict
    method: dict
    spheres: list
    lamps: list = field(default_factory=list)
    controller: dict = field(default_factory=dict)     # the controller's identity (board id, firmware) it was shot on

    def as_dict(self) -> dict:
        return {"schema": SCHEMA, "id": self.id, "date": self.date, "controller": self.controller,
                "camera": self.camera, "method": self.method, "spheres": self.spheres,
                "lamps": [vars(x) for x in self.lamps]}

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        known = LampResult.__dataclass_fields__
        return cls(id=d["id"], date=d["date"], camera=d.get("camera") or {}, method=dict(d.get("method") or {}),
                   spheres=list(d.get("spheres") or []), controller=dict(d.get("controller") or {}),
                   lamps=[LampResult(**{k: v for k, v in x.items() if k in known}) for x in d["lamps"]])

    def renew(self):
        """A new id and date (a new version of the calibration)."""
        digest = hashlib.sha256(json.dumps(self.as_dict()["lamps"], sort_keys=True).encode()).hexdigest()[:8]
        self.id = f"cal-{time.strftime('%Y%m%d-%H%M%S')}-{digest}"
        self.date = time.strftime("%Y-%m-%dT%H:%M:%S%z")


def calibrate(source, sphere_radius_mm: float, *, spheres: int | None = None, lamps: list[int] | None = None,
              reference: dict | None = None, shell_radius_mm: float | None = None,
              shell_sigma_mm: float = SHELL_SIGMA_MM, tolerance_mm: float = 3.0, camera: dict | None = None,
              reference_label: str = "nominal", progress=None, sphere_hints: list | None = None) -> Calibration:
    """Calibrate the lamps of `lamps` (default all) from the capture `source`: a stack folder or Stack, or a list
    of them (one sphere moved between positions, or several targets: every capture's spheres add rays).

    reference: {lamp: position} to compare with (nominal, or the previous calibration; reference_label says
    which, for the messages). shell_radius_mm: the dome
    radius for the shell prior (default: the median distance of the reference positions from the origin), known to
    +-2 mm (a uniform +-2 mm has a standard deviation of 2/sqrt(3) = 1.15 mm: the prior's sigma). camera: the
    camera model (default: each capture's own, stack.json 'camera'). sphere_hints: [(col, row)] pixel positions
    of the balls, for a target whose balls the detection does not find by itself."""
    sources = source if isinstance(source, (list, tuple)) else [source]
    stacks = [s if isinstance(s, st.Stack) else st.open_stack(s) for s in sources]
    seen: list[Seen] = []               # every lamp's glint (or none) on every ball of every capture
    found_all: list[tuple[Sphere, dict]] = []
    reference = {} if reference is None else reference
    notes: list[str] = []                # what the sphere detection left out, and why
    for stack in stacks:
        _gather_glints(stack, camera or stack.camera, sphere_radius_mm, spheres, reference, seen, found_all,
                       sphere_hints, notes)
    if shell_radius_mm is None and reference:
        shell_radius_mm = float(np.median([np.linalg.norm(p) for p in reference.values()]))
    adjusted = _adjust_balls(found_all, seen, reference, shell_radius_mm, shell_sigma_mm, notes)
    lamp_seen: dict[int, list[Seen]] = {}
    for x in seen:
        lamp_seen.setdefault(x.lamp, []).append(x)
    wanted = lamps if lamps is not None else sorted(lamp_seen)
    results = []
    for j, lamp in enumerate(wanted):
        if lamp not in lamp_seen:
            results.append(LampResult(lamp, False, message=f"lamp {lamp}: no image in the capture"))
            continue
        rays = _rays(lamp_seen[lamp], found_all, adjusted, reference.get(lamp), shell_radius_mm)
        results.append(_solve_one(lamp, rays, reference.get(lamp), shell_radius_mm, shell_sigma_mm,
                                  tolerance_mm, reference_label))
        if progress:
            progress(j + 1, len(wanted))
    method = {"reference": reference_label, "spheres": len(found_all), "sphere_radius_mm": sphere_radius_mm,
              "sphere_radius_used_mm": round(adjusted.radius_mm, 4),
              "sphere_radius_from_glints_mm": (None if adjusted.measured_radius_mm is None
                                               else round(adjusted.measured_radius_mm, 4)),
              "sphere_radius_sigma_mm": (None if adjusted.measured_radius_sigma_mm is None
                                         else round(adjusted.measured_radius_sigma_mm, 4)),
              "shell_radius_mm": shell_radius_mm, "shell_sigma_mm": shell_sigma_mm, "tolerance_mm": tolerance_mm,
              "capture": str(stacks[0].root) if len(stacks) == 1 else [str(s.root) for s in stacks],
              "depth": "spheres rest on the baseplate (z = radius); limb depth kept as a check",
              "centres": ("refined from every lamp's glints (bundle adjustment), the limb's centre as a prior"
                          if adjusted.refined else "the limbs' (too few lamps to refine them from the glints)"),
              "sphere_notes": notes}
    cal = Calibration(id="", date="", camera=found_all[0][1], method=method,
                      spheres=[_sphere_dict(s, c, adjusted, i) for i, (s, c) in enumerate(found_all)],
                      lamps=results, controller=_controller_of(stacks[0]))
    cal.renew()
    return cal


@dataclass
class Seen:
    """One lamp's glint on one ball (None: the ball shows none)."""
    lamp: int
    sphere: int                 # index into the calibration's balls
    glint: Glint | None


MOVED_NOTE_MM = 0.3    # a ball the glints moved this far from its limb's centre is named (its limb was pulled)
DIAMETER_NOTE = 0.001  # the glints' diameter this share from the given one (and 3 sigmas) is said


def _gather_glints(stack: st.Stack, cam: dict, sphere_radius_mm: float, spheres: int | None, reference: dict,
                   seen: list, found_all: list, hints: list | None = None, notes: list | None = None):
    """One capture's spheres (appended to found_all, numbered on from those before) and every lamp's glint on
    every sphere (appended to seen); the capture's own lamp positions join `reference` where it has none."""
    if not cam or "fx" not in cam:
        raise ValueError(f"{stack.root}: no camera model in the stack: calibration needs the camera's "
                         "intrinsics and position (stack.json 'camera', see docs/stack-format.md, or a camera "
                         "file: dome camera-calibrate)")
    imgs = np.stack([(stack.read(i) * MONO).sum(axis=2) for i in range(len(stack.images))])
    found = find_spheres(target_image(imgs), cam, sphere_radius_mm, expected=spheres, hints=hints, notes=notes)
    base = len(found_all)
    for s in found:
        s.index += base
        found_all.append((s, cam))
    for im in stack.images:
        p = stack.lamp(im.lamp).position_mm
        if p is not None:
            reference.setdefault(im.lamp, p)
    for i, lamp in enumerate(stack.lamp_indices):
        ref = reference.get(lamp)
        for s in found:
            seen.append(Seen(lamp, s.index, highlight(imgs[i], s, expected=None if ref is None
                                                      else predicted_glint(cam, s, ref))))


def _adjust_balls(found_all: list, seen: list, reference: dict, shell_radius_mm, shell_sigma_mm: float,
                  notes: list) -> Adjusted:
    """The balls' centres refined from the glints (adjust.py), set in place; a ball that moved far from its limb's
    centre, or whose glints disagree with the others', is named in `notes`."""
    sightings = []
    for x in seen:
        if x.glint is None:
            continue
        s, cam = found_all[x.sphere]
        ray = pixel_rays(cam, np.array([x.glint.col]), np.array([x.glint.row]))[0]
        sightings.append(Sighting(x.lamp, x.sphere, np.asarray(cam["position_mm"], float), ray,
                                  _ray_sigma_rad(x.glint, s)))
    given = found_all[0][0].radius_mm
    limb_centres = np.array([s.centre_mm for s, _ in found_all])
    starts = {k: np.asarray(v, float) for k, v in reference.items()}

    def adjusted(fit_radius: bool) -> Adjusted:
        return refine_centres(sightings, limb_centres, given, starts, shell_radius_mm, shell_sigma_mm,
                              fit_radius=fit_radius)

    adj = adjusted(True)
    if not adj.refined:
        return adj
    if adj.measured_radius_mm is not None and abs(adj.measured_radius_mm - given) > max(
            DIAMETER_NOTE * given, 3 * adj.measured_radius_sigma_mm):
        notes.append(f"the balls' glints say they are {2 * adj.radius_mm:.2f} ± "
                     f"{2 * adj.measured_radius_sigma_mm:.2f} mm across, not {2 * given:g} mm as given: the "
                     "measured size is used (measure a ball with calipers and give it with --sphere-diameter-mm)")
    else:       # the given size holds: a true diameter is more exact than the glints' estimate of it
        adj = replace(adjusted(False), measured_radius_mm=adj.measured_radius_mm,
                      measured_radius_sigma_mm=adj.measured_radius_sigma_mm)
    for (s, _), c, moved, scale in zip(found_all, adj.centres_mm, adj.moved_mm, adj.ray_scale):
        s.centre_mm = c
        s.radius_mm = adj.radius_mm
        where = f"the ball at pixel ({s.centre_px[0]:.0f}, {s.centre_px[1]:.0f})"
        if moved > MOVED_NOTE_MM:
            notes.append(f"{where}: its glints put it {moved:.2f} mm from where its limb did (the limb was pulled "
                         "by something beside it): the glints' centre is used")
        if scale > 1:
            notes.append(f"{where}: its glints sit {scale:.1f} times further from their lamps than the "
                         "other balls' (a dented or dirty ball, or one that moved during the capture): its rays are "
                         "weighted down")
    return adj


def _ray_sigma_rad(glint: Glint, s: Sphere) -> float:
    """A glint's reflected ray's angular standard error, rad: its position's sigma over the ball's radius, twice
    (a mirror turns the ray by twice its normal's turn)."""
    return 2 * glint.sigma_px / s.radius_px


def _rays(lamp_seen: list, found_all: list, adj: Adjusted, ref, shell_radius_mm) -> list:
    """[(sphere index, (point, direction, sigma_mm) or None)] for one lamp: its reflected ray off every ball and
    how far from the lamp that ray may pass (the glint's angular sigma over the distance to the lamp)."""
    out = []
    for x in lamp_seen:
        s, cam = found_all[x.sphere]
        got = reflected_ray(cam, s, x.glint.col, x.glint.row) if x.glint else None
        if got is None:
            out.append((x.sphere, None))
            continue
        p, d = got
        far = np.linalg.norm(np.asarray(ref, float) - p) if ref is not None else (shell_radius_mm or 500.0)
        out.append((x.sphere, (p, d, _ray_sigma_rad(x.glint, s) * far * adj.noise_scale * adj.ray_scale[x.sphere])))
    return out


def _solve_one(lamp: int, lamp_rays: list, ref, shell_radius_mm, shell_sigma_mm: float, tolerance_mm: float,
               reference_label: str) -> LampResult:
    """One lamp's position from its reflected rays (weighted by their sigmas), compared with its reference
    position."""
    P = [r[0] for _, r in lamp_rays if r is not None]
    D = [r[1] for _, r in lamp_rays if r is not None]
    S = [r[2] for _, r in lamp_rays if r is not None]
    missing = [i for i, r in lamp_rays if r is None]
    try:
        sol = solve_lamp(np.array(P).reshape(-1, 3), np.array(D).reshape(-1, 3), shell_radius_mm, shell_sigma_mm,
                         start=ref, ray_sigmas_mm=np.array(S) if S else None)
    except LampError as exc:
        why = ("no highlight on any sphere — did the lamp fire?" if not P else str(exc))
        return LampResult(lamp, False, message=f"lamp {lamp}: {why}")
    pos = sol.position_mm
    change = float(np.linalg.norm(pos - ref)) if ref is not None else None
    msg = ""
    if missing:
        msg = f"no highlight on sphere(s) {', '.join(map(str, missing))}"
    if sol.off_shell_mm is not None:
        msg = (msg + "; " if msg else "") + (
            f"its rays put it {abs(sol.off_shell_mm):.1f} mm {'outside' if sol.off_shell_mm > 0 else 'inside'} the "
            "dome shell (mounted deeper or shallower than the others?): placed by its rays alone")
    if change is not None and change > tolerance_mm:
        msg = (msg + "; " if msg else "") + f"moved {change:.1f} mm from the {reference_label} position"
    return LampResult(lamp, True, pos.round(4).tolist(), (pos / np.linalg.norm(pos)).round(6).tolist(),
                      round(sol.bound95_mm, 4), round(sol.residual_mm, 4), sol.rays_used,
                      None if change is None else round(change, 4), msg)


def add_outputs(cal: Calibration, white, *, target_height_mm: float = 0.0, grid: tuple | None = None,
                camera: dict | None = None) -> list:
    """Measure every calibrated lamp's output from the white-target capture `white` (folder or Stack) at the
    calibration's positions, and store gain, intensity, colour (and grid) in `cal` (a new version). Returns the
    lamps that failed (LampOutput with its message); they keep no output."""
    from .intensity import LampOutput, measure_outputs

    stack = white if isinstance(white, st.Stack) else st.open_stack(white)
    cam = camera or stack.camera or cal.camera
    if not cam or "fx" not in cam:
        raise ValueError(f"{stack.root}: no camera model for the white-target capture")
    positions = {r.lamp: np.asarray(r.position_mm) for r in cal.lamps if r.ok}
    images = {lamp: stack.read(i) for i, lamp in enumerate(stack.lamp_indices) if lamp in positions}
    outs = measure_outputs(images, positions, cam, target_height_mm=target_height_mm, grid=grid)
    by_lamp = {o.lamp: o for o in outs}
    for r in cal.lamps:
        o = by_lamp.get(r.lamp)
        if o is not None and o.ok:
            r.gain, r.intensity, r.colour, r.grid = o.gain, o.intensity, o.colour, o.grid
    cal.method = dict(cal.method, intensity={"capture": str(stack.root), "target_height_mm": target_height_mm,
                                             "grid": list(grid) if grid else None,
                                             "normalised": "every channel to the median lamp"})
    cal.renew()
    return [o for o in outs if not o.ok] + [LampOutput(lamp, False, message=f"lamp {lamp}: no white-target image")
                                            for lamp in positions if lamp not in images]


def target_image(imgs: np.ndarray) -> np.ndarray:
    """The (H, W) image the spheres are found in, from the (N, H, W) capture: the per-pixel maximum over the lit
    frames (dark ones, a dead lamp's, left out).

    Why the maximum: a ball casts a shadow beside itself under every lamp, so in the mean or the median of a
    capture the plate right around a ball is darker than the ball's own rim (which mirrors the lit plate), and
    the limb's step changes sign from one side to the other; in the maximum every plate point is lit by some lamp,
    and the limb is everywhere the step from the rim (the plate mirrored at the ball's reflectance) up to the
    plate. The lamps' glints in the maximum are small points that the limb fit's outlier rejection drops. With
    only a few lamps some shadows survive even in the maximum: capture the whole sequence for a calibration.
    (The bench: 0.93 mm rms with the mean and a half-level contour, 0.50 mm with this and limb_fit.)"""
    level = imgs.reshape(len(imgs), -1).mean(axis=1)
    lit = imgs[level >= 0.1 * np.median(level)]
    return lit.max(axis=0)


def _controller_of(stack: st.Stack) -> dict:
    """The controller identity a capture session recorded (session.json), or {} for other stacks."""
    try:
        return dict(json.loads((stack.root / "session.json").read_text()).get("controller") or {})
    except (OSError, json.JSONDecodeError):
        return {}


def _sphere_dict(s: Sphere, cam: dict, adj: Adjusted, i: int) -> dict:
    """A found sphere for the file; depth_check_mm: the limb's own depth minus the plane prior's (a tilted or
    lifted ball, or a wrong diameter, shows here); moved_by_glints_mm: how far the glints moved its centre from the
    limb's; glint_spread: its glints' rms distance from their lamps in their own sigmas; ray_weight: 1, or less for
    a ball whose glints disagree with the others'."""
    prior = float(np.linalg.norm(s.centre_mm - np.asarray(cam["position_mm"], dtype=float)))
    return {"index": s.index, "centre_px": [round(v, 3) for v in s.centre_px], "radius_px": round(s.radius_px, 3),
            "centre_mm": np.round(s.centre_mm, 4).tolist(), "limb_rms_px": round(s.limb_rms_px, 4),
            "depth_check_mm": round(s.depth_from_limb_mm - prior, 3),
            "moved_by_glints_mm": round(float(adj.moved_mm[i]), 4),
            "glint_spread": None if not np.isfinite(adj.spread[i]) else round(float(adj.spread[i]), 3),
            "ray_weight": round(1.0 / float(adj.ray_scale[i]) ** 2, 3)}


def merge(previous: dict, new: Calibration) -> Calibration:
    """After servicing: the re-measured lamps from `new`, every other lamp kept from `previous`; history kept."""
    measured = {r.lamp: r for r in new.lamps}
    known = LampResult.__dataclass_fields__
    kept = [LampResult(**{k: v for k, v in x.items() if k in known}) for x in previous["lamps"]
            if x["lamp"] not in measured]
    had_output = {x["lamp"] for x in previous["lamps"] if x.get("gain")}
    for r in measured.values():
        if r.ok and r.lamp in had_output and r.gain is None:   # a new flash unit: its old output no longer holds
            r.message = (r.message + "; " if r.message else "") + ("output not re-measured: capture the white "
                                                                   "target (dome calibrate --white)")
    new.lamps = sorted(kept + list(measured.values()), key=lambda r: r.lamp)
    new.method = dict(new.method, partial=sorted(measured), previous=previous["id"],
                      history=previous.get("method", {}).get("history", []) + [previous["id"]])
    return new


def write_calibration(cal: Calibration, path: Path, report: bool = True) -> Path:
    """The calibration file and beside it its exports — `.lp` (directions), `.dome` (relight: positions, output)
    — and the HTML report (`.html`); each written atomically, the calibration file last, so a file under the
    calibration's name is always complete and its exports are already there."""
    path = Path(path)
    good = [r for r in cal.lamps if r.ok]
    atomic_write_bytes(path.with_suffix(".lp"), lp_text([(f"lamp{r.lamp:02d}", r.direction) for r in good]).encode())
    atomic_write_bytes(path.with_suffix(".dome"), dome_json(
        [r.position_mm for r in good], camera=cal.camera,
        gains=[r.gain for r in good] if any(r.gain for r in good) else None, label=cal.id,
        notes="lamps " + ", ".join(str(r.lamp) for r in good)).encode())
    if report:
        from .report import write_report

        write_report(cal.as_dict(), path.with_suffix(".html"))
    atomic_write_json(path, cal.as_dict())
    return path


def load_calibration(path: Path) -> dict:
    """A calibration file as a dict (schema checked)."""
    return read_versioned_json(path, SCHEMA, "calibration file")
