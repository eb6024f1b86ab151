"""Lamp-calibration accuracy on a rendered capture with ground truth: four 2-inch chrome balls spread over
+-170 x +-120 mm on the baseplate, placed with up to 5 mm error; 64 lamps moved along the dome shell by up to
+-10 mm and off it by +-2 mm; 1600x1200 camera, supersampled glints, lens blur, shot and read noise, saturation.
Everything goes through the real detection (spheres, highlights) and the solver. Prints the error per lamp tier
and with fewer spheres, on balls rendered as real ones look (shadows, mirrored plate and neighbours, bloom), and
the lamps' output measured on a rendered white card, then the grid of set-ups (black, grey, white plates x dark and
lit dome interiors). Last line: calibration lamps=N spheres=S max_mm=X rms_mm=Y for the worst set-up of the grid
Usage: python bench/calibration.py
"""
import sys
import time
from pathlib import Path

import numpy as np

from dome import stack as st
from dome.calibration import calibrate
from dome.calibration.calibrate import add_outputs
from dome.sim.calibscene import CalibrationScene, WhiteTargetScene, generate, generate_white

ROOT = Path(__file__).resolve().parent.parent


def errors(cal, truth):
    return {r.lamp: float(np.linalg.norm(np.array(r.position_mm) - truth[r.lamp])) for r in cal.lamps if r.ok}


def main():
    cap = ROOT / "build/bench/calibration-capture"
    if not (cap / "stack.json").exists():
        print("rendering the calibration capture (64 lamps) ...", file=sys.stderr)
        generate(cap, CalibrationScene())
    s = st.open_stack(cap)
    truth = np.array(s.truth["lamp_positions_mm"])
    tiers = s.truth["scene"]["dome"]["per_tier"]
    els = s.truth["scene"]["dome"]["tiers_deg"]
    t = time.perf_counter()
    cal = calibrate(s, 25.4)
    sec = time.perf_counter() - t
    e = errors(cal, truth)
    start = 0
    for n, el in zip(tiers, els):
        v = np.array([e[k] for k in range(start, start + n) if k in e])
        b = np.array([r.bound95_mm for r in cal.lamps if r.ok and start <= r.lamp < start + n])
        print(f"tier {el:4.0f} deg ({n} lamps): rms {np.sqrt(np.mean(v ** 2)):.2f} mm, max {v.max():.2f} mm, "
              f"95 % bound median {np.median(b):.2f} mm")
        start += n
    for k in (2, 3):
        ek = np.array(list(errors(calibrate(s, 25.4, spheres=k), truth).values()))
        print(f"with {k} spheres: rms {np.sqrt(np.mean(ek ** 2)):.2f} mm, max {ek.max():.2f} mm")
    print(f"the balls' diameter from the glints: {2 * cal.method['sphere_radius_from_glints_mm']:.3f} +- "
          f"{2 * cal.method['sphere_radius_sigma_mm']:.3f} mm (true 50.8)")
    for given in (50.6, 50.9):      # within the limbs' 1 % check: the glints' diameter is used
        wrong = calibrate(s, given / 2)
        ew = np.array(list(errors(wrong, truth).values()))
        print(f"given {given} mm: {2 * wrong.method['sphere_radius_used_mm']:.3f} mm used, rms "
              f"{np.sqrt(np.mean(ew ** 2)):.2f} mm, max {ew.max():.2f} mm")
    # Lamp output from a white card rendered at the true lamp positions, measured at the calibrated ones.
    white = ROOT / "build/bench/calibration-white"
    if not (white / "stack.json").exists():
        print("rendering the white-target capture (64 lamps) ...", file=sys.stderr)
        generate_white(white, WhiteTargetScene(lamp_positions_mm=truth.tolist()))
    w = st.open_stack(white)
    t = time.perf_counter()
    add_outputs(cal, w, target_height_mm=w.truth["scene"]["target_height_mm"], grid=(6, 8))
    wsec = time.perf_counter() - t
    true = np.array(w.truth["lamp_gains"])
    lit = [r for r in cal.lamps if r.gain]
    rel = np.array([r.gain for r in lit]) / (true[[r.lamp for r in lit]] / np.median(true, axis=0)) - 1
    print(f"output (white card, {len(lit)} lamps, {wsec:.1f} s): max error {100 * np.abs(rel).max():.2f} %, "
          f"rms {100 * np.sqrt(np.mean(rel ** 2)):.2f} %")
    # The same dome and balls as real balls look: cast shadows, the lit plate mirrored in the balls (and, beside
    # a low lamp's glint, the plate near that lamp as a saturated arc), the balls in each other, bloom.
    real = ROOT / "build/bench/calibration-capture-realistic"
    if not (real / "stack.json").exists():
        print("rendering the realistic calibration capture (64 lamps, ~5 min) ...", file=sys.stderr)
        generate(real, CalibrationScene(shadows=True, reflections=True, bloom=0.01))
    r = st.open_stack(real)
    real_cal = calibrate(r, 25.4)
    er = errors(real_cal, np.array(r.truth["lamp_positions_mm"]))
    every = np.array(list(er.values()))
    print(f"realistic balls (shadows, mirrored plate and neighbours, bloom): {len(every)} lamps, rms "
          f"{np.sqrt(np.mean(every ** 2)):.2f} mm, max {every.max():.2f} mm; per tier:")
    start = 0
    for n, el in zip(tiers, els):
        v = np.array([er[k] for k in range(start, start + n) if k in er])
        print(f"  tier {el:4.0f} deg ({n} lamps): rms {np.sqrt(np.mean(v ** 2)):.2f} mm, max {v.max():.2f} mm")
        start += n
    moved = [sp["moved_by_glints_mm"] for sp in real_cal.spheres]
    print(f"  the balls' centres moved by the glints {min(moved):.3f}-{max(moved):.3f} mm from their limbs' "
          f"(truth: {_ball_errors(real_cal, r)})")
    ev = np.array(list(e.values()))
    print(f"solve time {sec:.1f} s for {len(s.images)} images")
    print(f"(the main set-up: lamps={len(ev)} spheres={cal.method['spheres']} max_mm={ev.max():.2f} "
          f"rms_mm={np.sqrt(np.mean(ev ** 2)):.2f})")
    lamp_check_rates()
    worst = setups_grid()
    print(f"calibration lamps={worst['lamps']} spheres={worst['spheres']} max_mm={worst['max']:.2f} "
          f"rms_mm={worst['rms']:.2f}   (the worst set-up: {worst['name']})")


def _ball_errors(cal, stack) -> str:
    truth = np.array([t["centre_mm"] for t in stack.truth["spheres"]])
    return ", ".join(f"{np.linalg.norm(truth - np.array(b['centre_mm']), axis=1).min():.3f}" for b in cal.spheres) + " mm off"


def lamp_check_rates(renders: int = 20) -> None:
    """The lamp check without spheres (fit/lampcheck.py) over `renders` renders each of a matte relief and the
    glossy coin (320x240, 64 near lamps): in each, one lamp knocked 5 mm across its line and one 1 mm; a detection
    is the 5 mm lamp named, a false alarm any other lamp named (the 1 mm one included)."""
    import tempfile

    from dome.fit.lampcheck import check_lamps
    from dome.fit.pipeline import fit_stack
    from dome.sim import synth

    nominal = synth.DomeGeometry().nominal_positions()
    rng = np.random.default_rng(7)
    objects = {"matte relief": dict(lobe=synth.Lobe(kind="none"),
                                    relief=synth.Relief(gold_albedo=(0.5, 0.4, 0.3), silver_albedo=(0.4, 0.4, 0.4))),
               "glossy coin": {}}
    for name, scene_kw in objects.items():
        found = false = 0
        reads, bars, check_s = [], [], []
        t0 = time.perf_counter()
        for i in range(renders):
            knocked, slight = rng.choice(len(nominal), 2, replace=False)
            true = nominal.copy()
            for k, mm in ((knocked, 5.0), (slight, 1.0)):
                u = nominal[k] / np.linalg.norm(nominal[k])
                t = np.cross(u, [0.0, 0.0, 1.0])
                a = rng.uniform(0, 2 * np.pi)
                true[k] += mm * (np.cos(a) * t / np.linalg.norm(t) + np.sin(a) * np.cross(u, t / np.linalg.norm(t)))
            with tempfile.TemporaryDirectory(prefix="dome-lampcheck-") as tmp:
                stack = synth.generate(Path(tmp) / "s", synth.Scene(camera=synth.CameraModel(320, 240), seed=100 + i,
                                                                    lamp_positions_mm=true.tolist(), **scene_kw))
                # (the stack records the nominal positions, as a calibration made before the knock would)
                fit_stack(stack, Path(tmp) / "fit")
                t1 = time.perf_counter()
                checks = check_lamps(Path(tmp) / "fit")
                check_s.append(time.perf_counter() - t1)
            flagged = {c.lamp for c in checks if c.flagged}
            found += knocked in flagged
            false += len(flagged - {int(knocked)})
            reads.append(next(c.offset_mm for c in checks if c.lamp == knocked))
            bars.append(checks[0].bar_mm)
        print(f"lamp check, {name} ({renders} renders, {time.perf_counter() - t0:.0f} s): the 5 mm lamp named in "
              f"{found} of {renders} (read {np.median(reads):.1f} mm median), false alarms {false} "
              f"({false / (renders * (len(nominal) - 1)):.2%} of the unmoved and 1 mm lamps); bar median "
              f"{np.median(bars):.1f} mm; the check itself {np.median(check_s):.1f} s median")


def setups_grid() -> dict:
    """Black (2 %), grey (18 %) and white (80 %) plates x a dark and a lit (0.3) dome interior, the main scene
    otherwise: per set-up the balls used and the lamps' RMS and max error; returns the worst (by RMS)."""
    rows = []
    for plate in (0.02, 0.18, 0.80):
        for interior in (0.0, 0.3):
            name = f"plate {plate:.2f}, interior {interior:.1f}"
            path = ROOT / f"build/bench/calibration-grid-{plate:.2f}-{interior:.1f}"
            if not (path / "stack.json").exists():
                print(f"rendering the set-up {name} (64 lamps) ...", file=sys.stderr)
                generate(path, CalibrationScene(baseplate_albedo=plate, interior_radiance=interior))
            g = st.open_stack(path)
            try:
                cal = calibrate(g, 25.4)
            except Exception as exc:  # (a set-up no method copes with is a row too)
                print(f"  {name}: no calibration ({exc})")
                rows.append({"name": name, "lamps": 0, "spheres": 0, "rms": float("inf"), "max": float("inf")})
                continue
            e = np.array(list(errors(cal, np.array(g.truth["lamp_positions_mm"])).values()))
            rows.append({"name": name, "lamps": len(e), "spheres": cal.method["spheres"],
                         "rms": float(np.sqrt(np.mean(e ** 2))), "max": float(e.max())})
            print(f"  {name}: {cal.method['spheres']} balls ({_ball_errors(cal, g)}), {len(e)} lamps, rms "
                  f"{rows[-1]['rms']:.2f} mm, max {rows[-1]['max']:.2f} mm" + "".join(f"\n    {n}" for n in cal.method.get("sphere_notes") or []))
    return max(rows, key=lambda r: r["rms"])


if __name__ == "__main__":
    if sys.argv[1:] == ["--lamp-check"]:      # (that part alone)
        lamp_check_rates()
    else:
        main()
