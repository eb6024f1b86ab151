"""Previews (16-bit PNG), plots and a small HTML summary of a fit folder; with ground truth (synthetic stacks),
the angular error of the normals against it."""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from .. import stack as st
from .kernels.layout import MODEL_NAMES
from .pipeline import read_map, read_visibility, visibility_levels


def angular_error_deg(n: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-pixel angle (degrees) between two (H, W, 3) normal maps."""
    nn = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    tt = truth / np.maximum(np.linalg.norm(truth, axis=-1, keepdims=True), 1e-12)
    return np.degrees(np.arccos(np.clip((nn * tt).sum(-1), -1, 1)))


def read_normals(path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) unit normals from a ground-truth file: DiLiGenT's text (H·W rows, row by row; `shape` (H, W)
    needed), an 8- or 16-bit PNG holding (n + 1) / 2 per channel, or a float image (EXR) of the normals."""
    path = Path(path)
    if path.suffix.lower() == ".txt":
        if shape is None:
            raise st.StackError(f"{path}: the image size is needed to read normals from text")
        n = np.loadtxt(path, ndmin=2)
        if n.shape != (shape[0] * shape[1], 3):
            raise st.StackError(f"{path}: {n.shape[0]} rows of {n.shape[1]}, not {shape[0]}x{shape[1]} pixels of 3")
        n = n.reshape(shape[0], shape[1], 3)
    elif path.suffix.lower() == ".png":
        n = st.read_image(path, encoding="linear") * 2.0 - 1.0
    else:
        n = st.read_image(path, encoding="linear")
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 1e-6, n / np.maximum(norm, 1e-12), 0.0).astype(np.float32)


def truth_errors(fit_dir: Path, truth_stack: st.Stack | None = None, normals: Path | None = None) -> dict | None:
    """Mean / median / p95 angular error of normals.exr and normals_ls.exr over the object mask, against the
    fitted stack's ground truth (or that of `truth_stack`, e.g. the synthetic stack a session replayed, or the
    normal map file `normals`, read by read_normals, over the fitted stack's mask); None without ground truth."""
    if truth_stack is not None:
        t = {k: str(truth_stack.root / v) for k, v in truth_stack.truth.items() if k in ("normals", "mask")}
    else:
        t = json.loads((Path(fit_dir) / "fit.json").read_text()).get("truth") or {}
    if normals is not None:
        t = dict(t, normals=str(normals))
    if "normals" not in t:
        return None
    valid = read_map(fit_dir, "valid.png")[..., 0] > 0.5
    tn = read_normals(Path(t["normals"]), valid.shape)
    mask = st.read_image(Path(t["mask"]), encoding="linear")[..., 0] > 0.5 if "mask" in t else np.ones(tn.shape[:2], bool)
    out = {}
    for name in ("normals", "normals_ls"):
        e = angular_error_deg(read_map(fit_dir, f"{name}.exr"), tn)[mask & valid]
        out[name] = {"mean": float(e.mean()), "median": float(np.median(e)), "p95": float(np.percentile(e, 95))}
    out["ratio_ls_over_fit"] = out["normals_ls"]["mean"] / max(out["normals"]["mean"], 1e-9)
    out["pixels"] = int((mask & valid).sum())
    return out


def write_previews(fit_dir: Path) -> list[str]:
    """normals.png (colour-coded (n+1)/2), albedo.png (sRGB, exposed to the 99.5th percentile), gloss.png
    (log of the quotient maximum), shadows.png (shadow_fraction, when the fit has a visibility map), ambient.png
    (the ambient floor, sRGB, exposed to its own 99.5th percentile, when the fit has one), model.png (which
    reflectance model gave each normal: MODEL_COLOURS), 16-bit PNG."""
    fit_dir = Path(fit_dir)
    n = read_map(fit_dir, "normals.exr")
    valid = read_map(fit_dir, "valid.png")[..., :1] > 0.5
    st.write_image(fit_dir / "normals.png", np.where(valid, (n + 1) / 2, 0), "uint16")
    a = read_map(fit_dir, "albedo.exr")
    scale = np.percentile(a[valid[..., 0]], 99.5) if valid.any() else 1.0
    st.write_image(fit_dir / "albedo.png", st.linear_to_srgb(a / max(scale, 1e-6)), "uint16")
    q = read_map(fit_dir, "quotient_max.exr")
    st.write_image(fit_dir / "gloss.png", np.clip(np.log10(np.maximum(q, 1)) / 2, 0, 1), "uint16")
    files = ["normals.png", "albedo.png", "gloss.png"]
    m = json.loads((fit_dir / "fit.json").read_text())
    if "visibility.tif" in m.get("maps", []):
        st.write_image(fit_dir / "shadows.png", shadow_fraction(read_visibility(fit_dir, len(m["lamps"])),
                                                                len(m["lamps"]))[..., None], "uint16")
        files.append("shadows.png")
    if "ambient.exr" in m.get("maps", []):
        amb = read_map(fit_dir, "ambient.exr")
        lit = valid[..., 0] & (amb.max(axis=-1) > 0)
        top = np.percentile(amb[lit], 99.5) if lit.any() else 1.0
        st.write_image(fit_dir / "ambient.png", st.linear_to_srgb(np.clip(amb / max(top, 1e-6), 0, 1)), "uint16")
        files.append("ambient.png")
    if "model.exr" in m.get("maps", []):
        model = read_map(fit_dir, "model.exr")[..., 0].astype(np.int64).clip(0, len(MODEL_COLOURS) - 1)
        st.write_image(fit_dir / "model.png", np.where(valid, MODEL_COLOURS[model], 0), "uint16")
        files.append("model.png")
    return files


# model.png: each reflectance model a pixel's normal can come from, its colour's name and RGB (the model map's values index
# MODEL_NAMES).
MODEL_PALETTE = {"lambert": ("grey", (0.5, 0.5, 0.5)), "rough_diffuse": ("ochre", (0.8, 0.6, 0.2)),
                 "lorentzian_lobe": ("blue", (0.2, 0.4, 0.9)), "microfacet_lobe": ("red", (0.9, 0.2, 0.2))}
MODEL_COLOURS = np.array([MODEL_PALETTE[name][1] for name in MODEL_NAMES], dtype=np.float32)


def shadow_fraction(vis: np.ndarray, lamps: int) -> np.ndarray:
    """(H, W) float32: the fraction of the lamps whose visibility at the pixel is below one half (white = in
    shadow under many lamps: the relief's hollows, the ground beside a tall object)."""
    count = np.zeros(vis.shape[:2], dtype=np.float32)
    for k in range(lamps):
        count += visibility_levels(vis, k) < 0.5
    return count / max(lamps, 1)


def write_plots(fit_dir: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fit_dir = Path(fit_dir)
    m = json.loads((fit_dir / "fit.json").read_text())
    files = []
    counts = np.array(m["histogram"]["counts"], dtype=float)
    lo, hi = m["histogram"]["log10_range"]
    edges = np.logspace(lo, hi, len(counts) + 1)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.stairs(counts, edges, fill=True)
    ax.set_xscale("log")
    ax.set_xlabel("specular quotient (measured / Lambertian prediction)")
    ax.set_ylabel("samples (lamp x pixel)")
    ax.set_title("Specular quotient")
    fig.tight_layout()
    fig.savefig(fit_dir / "plot_quotient.png", dpi=110)
    plt.close(fig)
    files.append("plot_quotient.png")
    sc_path = fit_dir / ".scatter.npy"
    if sc_path.exists():
        sc = np.load(sc_path)
        fig, ax = plt.subplots(figsize=(4.5, 4.5))
        ax.scatter(sc[:, 0], sc[:, 1], s=1, alpha=0.3)
        lim = max(1.0, float(np.nanpercentile(sc[:, :2], 99.5)) if len(sc) else 1.0)
        ax.plot([0, lim], [0, lim], "k--", lw=0.8)
        ax.set_xlim(0, lim)
        ax.set_ylim(0, lim)
        ax.set_xlabel("diffuse normal: angle from z (deg)")
        ax.set_ylabel("specular normal: angle from z (deg)")
        ax.set_title("Specular vs diffuse normal")
        fig.tight_layout()
        fig.savefig(fit_dir / "plot_specular_vs_normal.png", dpi=110)
        plt.close(fig)
        files.append("plot_specular_vs_normal.png")
    fig, axes = plt.subplots(1, 4, figsize=(12, 3))
    valid = read_map(fit_dir, "valid.png")[..., 0] > 0.5
    for ax, name in zip(axes, ("pa", "ps", "fa", "fs")):
        v = read_map(fit_dir, f"{name}.exr")[..., 0][valid]
        v = v[np.isfinite(v)]
        if v.size:
            lo_, hi_ = np.percentile(v, [1, 99])
            ax.hist(np.clip(v, lo_, hi_), bins=50)
        ax.set_title(name)
    fig.suptitle("Lobe parameters (1st-99th percentile)")
    fig.tight_layout()
    fig.savefig(fit_dir / "plot_lobe.png", dpi=100)
    plt.close(fig)
    files.append("plot_lobe.png")
    return files


def write_report(fit_dir: Path) -> Path:
    """Previews, plots and index.html in the fit folder; returns the HTML path."""
    fit_dir = Path(fit_dir)
    m = json.loads((fit_dir / "fit.json").read_text())
    previews = write_previews(fit_dir)
    plots = write_plots(fit_dir)
    truth = truth_errors(fit_dir)
    if truth:
        m["truth_errors"] = truth
        (fit_dir / "fit.json").write_text(json.dumps(m, indent=1))
    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>"
                   for k, v in m["stats"].items() if k != "models")
    if "models" in m["stats"]:
        rows += ("<tr><td>normals by model (model.png)</td><td>"
                 + ", ".join(f"{html.escape(k.replace('_', ' '))} ({MODEL_PALETTE[k][0]}) {100 * v:.1f} %"
                             for k, v in m["stats"]["models"].items()) + "</td></tr>")
    prm = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(v))}</td></tr>" for k, v in m["params"].items())
    tr = ""
    if (Path(fit_dir) / "lampcheck.json").exists():
        lc = json.loads((Path(fit_dir) / "lampcheck.json").read_text())
        worst = sorted(lc["lamps"], key=lambda c: -c["offset_mm"])[:5]
        bar = lc.get("bar_mm", lc["tolerance_mm"])
        tr += ("<h2>Lamp check</h2><p>" + ("<br>".join(html.escape(x) for x in lc["flagged"]) or
                                          f"every lamp within {bar:.1f} mm of its calibrated position")
               + (f"</p><p>{html.escape(lc['note'])}" if lc.get("note") else "")
               + "</p><p>largest offsets: " + ", ".join(f"lamp {c['lamp']} {c['offset_mm']:.1f} ± {c['sigma_mm']:.1f} mm"
                                                         for c in worst) + "</p>")
    if truth:
        tr += (f"<h2>Against ground truth ({truth['pixels']} object pixels)</h2><table>"
              f"<tr><th></th><th>mean</th><th>median</th><th>p95</th></tr>"
              + "".join(f"<tr><td>{k}</td><td>{truth[k]['mean']:.2f}&deg;</td><td>{truth[k]['median']:.2f}&deg;</td>"
                        f"<td>{truth[k]['p95']:.2f}&deg;</td></tr>" for k in ("normals", "normals_ls"))
              + f"</table><p>least squares / this fit: {truth['ratio_ls_over_fit']:.1f}x</p>")
    imgs = "".join(f'<figure><img src="{p}" width="320"><figcaption>{p}</figcaption></figure>' for p in previews)
    pl = "".join(f'<img src="{p}">' for p in plots)
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>Fit: {html.escape(m['name'])}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;
padding:2px 8px}} figure{{display:inline-block;margin:4px}}</style></head><body>
<h1>Photometric fit: {html.escape(m['name'])}</h1>
<p>{m['width']}&times;{m['height']} pixels, {len(m['lamps'])} lamps, {html.escape(m['geometry']['description'])};
selection <b>{html.escape(m['params']['selection'])}</b>; {m['seconds']} s.</p>
{imgs}{tr}<h2>Statistics</h2><table>{rows}</table><h2>Plots</h2>{pl}
<h2>Parameters</h2><table>{prm}</table><p>Maps: {', '.join(m['maps'])}</p></body></html>"""
    out = fit_dir / "index.html"
    out.write_text(doc)
    return out
