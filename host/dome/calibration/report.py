"""The calibration report: one self-contained HTML file (plots embedded) beside the calibration file — lamp
positions on the hemisphere, residual and 95 % bound per lamp, change from the previous calibration with the
tolerance, lamp output and colour when measured; lamps out of tolerance or failed in red."""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_bytes

RED, OK_COLOUR = "#d62728", "#1f77b4"


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _bad(r: dict, tol: float, against_previous: bool) -> bool:
    """Failed, too uncertain, or moved beyond tolerance since the previous calibration (a first calibration's
    change from the nominal positions is how far the dome was built off its design: shown, not an alarm)."""
    return not r["ok"] or (r.get("bound95_mm") is not None and r["bound95_mm"] > tol) or \
        (against_previous and r.get("change_mm") is not None and r["change_mm"] > tol)


def plots(cal: dict) -> dict[str, str]:
    """{name: base64 PNG} of the report's figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tol = cal["method"].get("tolerance_mm", 3.0)
    prev = cal["method"].get("reference") == "previous"   # changes measured against a previous calibration
    good = [r for r in cal["lamps"] if r["ok"]]
    out = {}
    # 1. Where the lamps are: azimuth around, zenith angle out from the pole (the camera's view of the dome).
    fig = plt.figure(figsize=(5.5, 5.5))
    ax = fig.add_subplot(projection="polar")
    for r in good:
        x, y, z = r["position_mm"]
        az, zen = np.arctan2(y, x), 90 - np.degrees(np.arctan2(z, np.hypot(x, y)))
        ax.scatter(az, zen, s=40, c=RED if _bad(r, tol, prev) else OK_COLOUR)
        ax.annotate(str(r["lamp"]), (az, zen), fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.set_rlim(0, 90)
    ax.set_rticks([30, 60, 90])
    ax.set_yticklabels(["60°", "30°", "0°"])
    ax.set_title("lamp positions (elevation rings; red: out of tolerance)", fontsize=9)
    out["hemisphere"] = _png(fig)
    # 2. Residual and bound per lamp.
    lamps = [r["lamp"] for r in good]
    fig, ax = plt.subplots(figsize=(9, 3))
    b = [r["bound95_mm"] for r in good]
    ax.bar(lamps, b, color=[RED if v > tol else OK_COLOUR for v in b], label="95 % bound")
    ax.plot(lamps, [r["residual_mm"] for r in good], "k.", label="ray residual (rms)")
    ax.axhline(tol, color=RED, lw=0.8, ls="--", label=f"tolerance {tol:g} mm")
    ax.set_xlabel("lamp")
    ax.set_ylabel("mm")
    ax.legend(fontsize=7)
    out["uncertainty"] = _png(fig)
    # 3. Change from the previous (or nominal) position.
    ch = [(r["lamp"], r["change_mm"]) for r in good if r.get("change_mm") is not None]
    if ch:
        fig, ax = plt.subplots(figsize=(9, 3))
        ax.bar([c[0] for c in ch], [c[1] for c in ch],
               color=[RED if prev and c[1] > tol else OK_COLOUR for c in ch])
        if prev:
            ax.axhline(tol, color=RED, lw=0.8, ls="--")
        ax.set_xlabel("lamp")
        ax.set_ylabel("change (mm)")
        ax.set_title("change from the " + ("previous calibration" if prev else "nominal (design) positions"),
                     fontsize=9)
        out["change"] = _png(fig)
    # 4. Output and colour.
    lit = [r for r in good if r.get("gain")]
    if lit:
        fig, ax = plt.subplots(figsize=(9, 3))
        g = np.array([r["gain"] for r in lit])
        ax.bar([r["lamp"] for r in lit], [r["intensity"] for r in lit], color="0.6", label="intensity")
        for c, name in zip(range(3), "RGB"):
            ax.plot([r["lamp"] for r in lit], g[:, c] / np.array([r["intensity"] for r in lit]), ".",
                    color="rgb"[c], label=f"{name} / luminance")
        ax.set_xlabel("lamp")
        ax.set_ylabel("relative to the median lamp")
        ax.legend(fontsize=7, ncol=4)
        out["output"] = _png(fig)
    return out


def tiers(lamps: list[dict], gap_deg: float = 5.0) -> list[list[dict]]:
    """The calibrated lamps grouped into the dome's rings by elevation (a new ring where sorted elevations jump by
    more than gap_deg), lowest first."""
    good = sorted((r for r in lamps if r["ok"]), key=lambda r: _elevation(r["position_mm"]))
    out: list[list[dict]] = []
    for r in good:
        if out and _elevation(r["position_mm"]) - _elevation(out[-1][-1]["position_mm"]) <= gap_deg:
            out[-1].append(r)
        else:
            out.append([r])
    return out


def _elevation(p) -> float:
    return float(np.degrees(np.arctan2(p[2], np.hypot(p[0], p[1]))))


def _balls_html(cal: dict) -> str:
    """The balls used, how each was located and trusted, what the detection said about them, and per ring of
    lamps their median 95 % bound and ray residual."""
    head = ("<tr><th>ball</th><th>centre (px)</th><th>centre (mm)</th><th>limb rms (px)</th><th>depth check (mm)</th>"
            "<th>moved by the glints (mm)</th><th>glint spread (sigmas)</th><th>ray weight</th></tr>")
    rows = []
    for b in cal.get("spheres") or []:
        weight = b.get("ray_weight", 1.0)
        cls = ' class="bad"' if weight < 1 else ""
        cells = [b["index"], ", ".join(f"{v:.1f}" for v in b["centre_px"]),
                 ", ".join(f"{v:.2f}" for v in b["centre_mm"]), f"{b['limb_rms_px']:.2f}",
                 f"{b['depth_check_mm']:.2f}", f"{b.get('moved_by_glints_mm', 0.0):.3f}",
                 "" if b.get("glint_spread") is None else f"{b['glint_spread']:.2f}", f"{weight:.2f}"]
        rows.append(f"<tr{cls}>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in cal["method"].get("sphere_notes") or [])
    ring_rows = "".join(
        f"<tr><td>{np.median([_elevation(r['position_mm']) for r in t]):.0f}°</td><td>{len(t)}</td>"
        f"<td>{np.median([r['bound95_mm'] for r in t]):.2f}</td><td>{np.median([r['residual_mm'] for r in t]):.2f}"
        "</td></tr>" for t in tiers(cal["lamps"]))
    return (f"<h2>balls</h2><p>Centres: {html.escape(str(cal['method'].get('centres', 'the limbs')))}.</p>"
            f"<table>{head}{''.join(rows)}</table>" + (f"<ul>{notes}</ul>" if notes else "") +
            "<h2>per ring of lamps</h2><table><tr><th>elevation</th><th>lamps</th><th>95 % bound median (mm)</th>"
            f"<th>ray residual median (mm)</th></tr>{ring_rows}</table>")


def write_report(cal: dict, path: Path) -> Path:
    """The HTML report for calibration `cal` (its dict) at `path`, atomically."""
    path = Path(path)
    tol = cal["method"].get("tolerance_mm", 3.0)
    prev = cal["method"].get("reference") == "previous"   # changes measured against a previous calibration
    figs = plots(cal)
    good = [r for r in cal["lamps"] if r["ok"]]
    bounds = [r["bound95_mm"] for r in good]
    rows = []
    for r in cal["lamps"]:
        cls = ' class="bad"' if _bad(r, tol, prev) else ""
        if r["ok"]:
            x, y, z = r["position_mm"]
            el = np.degrees(np.arctan2(z, np.hypot(x, y)))
            az = np.degrees(np.arctan2(y, x)) % 360
            cells = [f"{x:.1f}, {y:.1f}, {z:.1f}", f"{az:.1f}", f"{el:.1f}", f"{r['bound95_mm']:.2f}",
                     f"{r['residual_mm']:.2f}", "" if r.get("change_mm") is None else f"{r['change_mm']:.2f}",
                     "" if r.get("intensity") is None else f"{r['intensity']:.3f}",
                     "" if not r.get("colour") else " ".join(f"{c:.3f}" for c in r["colour"])]
        else:
            cells = ["failed"] + [""] * 7
        rows.append(f"<tr{cls}><td>{r['lamp']}</td>" + "".join(f"<td>{c}</td>" for c in cells) +
                    f"<td>{html.escape(r.get('message') or '')}</td></tr>")
    bad = [r["lamp"] for r in cal["lamps"] if _bad(r, tol, prev)]
    m = cal["method"]
    summary = (f"{len(good)} of {len(cal['lamps'])} lamps calibrated with {m.get('spheres')} sphere(s); 95 % bound "
               f"median {np.median(bounds):.2f} mm, worst {max(bounds):.2f} mm" if bounds else "no lamp calibrated")
    imgs = "".join(f'<h2>{name}</h2><img src="data:image/png;base64,{b64}">' for name, b64 in figs.items())
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(cal['id'])}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:2px 6px}} tr.bad td{{color:{RED};font-weight:bold}}</style></head><body>
<h1>Lamp calibration {html.escape(cal['id'])}</h1>
<p>{html.escape(cal['date'])} — {html.escape(summary)}. Tolerance {tol:g} mm.
{'Previous calibration: ' + html.escape(str(m.get('previous'))) + '.' if m.get('previous') else ''}
{'Re-measured lamps: ' + ', '.join(map(str, m['partial'])) + '.' if m.get('partial') else ''}</p>
<p><b>{'Out of tolerance or failed: lamps ' + ', '.join(map(str, bad)) if bad else 'Every lamp within tolerance.'}</b></p>
{imgs}
{_balls_html(cal)}
<h2>lamps</h2><table><tr><th>lamp</th><th>position (mm)</th><th>azimuth °</th><th>elevation °</th>
<th>95 % bound (mm)</th><th>residual (mm)</th><th>change (mm)</th><th>intensity</th><th>colour (R G B)</th>
<th>note</th></tr>
{''.join(rows)}</table></body></html>
"""
    atomic_write_bytes(path, doc.encode())
    return path
