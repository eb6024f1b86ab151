"""The fitting's parameters: every threshold of the method, with the paper's values (or ours, where the paper's
fixed band is replaced by the adaptive selection) as defaults."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from ..colour import REC709_LUMA

SELECTIONS = ("adaptive", "cumulative", "all")
JOINT_LOBES = ("lorentzian", "microfacet", "best", "auto")
MAP_COMPRESSIONS = ("none", "zip", "zips", "piz", "pxr24")


@dataclass
class FitParams:
    # --- step 1: normals and albedo
    selection: str = "adaptive"     # "adaptive" (default), "cumulative" (the paper's fixed band), "all" (plain LS)
    band_lo: float = 0.1            # cumulative band: keep samples whose normalised cumulative sum lies in [lo, hi]
    band_hi: float = 0.2
    pool: int = 1                   # 1: per pixel; 3: pool the 3x3 neighbourhood's samples into one regression
    mono_weights: tuple = REC709_LUMA   # monochrome = weighted sum of linear R, G, B (Rec. 709)
    # adaptive selection: start from a rank band of the lit samples, then iterate on the current normal's
    # predictions: drop lamps in attached shadow (l.n < min_cos), inside the specular cone around the mirror
    # direction, and samples whose quotient (measured / predicted) says cast shadow (< q_lo) or highlight (> q_hi).
    init_rank_lo: float = 0.25
    init_rank_hi: float = 0.60
    min_cos: float = 0.10           # l.n below this is attached shadow or too grazing to trust (84 deg)
    exclude_cone_deg: float = 30.0  # lamps this close to the mirror direction are not used for the diffuse fit
    q_lo: float = 0.85
    q_hi: float = 1.05
    iterations: int = 6             # at most this many, and fewer once the normal moves less than converge_deg
    converge_deg: float = 0.05      # between two iterations (what still changes then is noise at the band edges)
    joint_gain: float = 0.5         # keep the joint fit where its squared residual is below this x the Lambertian one
    joint_rel_max: float = 0.10     # and its rms residual below this share of its samples' mean: a lobe of another
                                    # shape (anisotropic, brushed) fits an isotropic one badly and bends the normal
    joint_lobe: str = "lorentzian"  # the joint fit's model: "lorentzian" (the paper's lobe, weighted by l.n),
                                    # "microfacet" (a GGX-shaped lobe, 1 / (1 + (w/ps)^2)^2, not weighted by l.n),
                                    # "best" (both, per pixel the smaller residual variance), "auto" (microfacet
                                    # where the mirror direction is lobe_peak_elev_deg above the horizon)
    lobe_peak_elev_deg: float = 30.0  # "auto": above this the lamps see the lobe's peak and both its flanks
    lm_iterations: int = 8          # Levenberg-Marquardt steps per pass of the joint fit
    lm_damping: float = 0.01        # its starting damping (relative to the diagonal): the first step from the biased
                                    # start is the one that overshoots; at 1e-3 it landed in a worse minimum more often
    gloss_gate: float = 1.5         # the joint fit runs only where some lamp's quotient exceeds this (a lobe to fit)
    matte_rank_lo: float = 0.15     # adaptive: where the gloss gate stays shut (no lobe to fit), the bounded
    matte_rank_hi: float = 0.50     # regression starts again from this lower rank band: on a matte
                                    # surface that does not follow Lambert's law (rough clay) the start above drifts
                                    # to its brighter samples (matte_rank_hi = 0: off)
    rough_diffuse: bool = True      # adaptive: where the gloss gate stays shut, fit the normal under Oren-Nayar's rough
                                    # diffuse model too, kept where its BIC beats Lambert's law on the same samples
    rough_min_tilt_deg: float = 10.0  # ... where stage 1's normal is at least this far from the camera's direction
                                    # (nearer, the model is all but Lambert's: the fit would cost and change nothing)
    lobe_refine: int = 1            # adaptive: passes of the joint normal + lobe fit after the bounded regression (0: off)
    min_samples: int = 6
    saturation: float = 0.98       # a sample with any raw channel at or above this is clipped: not fitted
    dark_level: float = 1e-3        # monochrome values below this are "no light" (after falloff correction)
    # --- steps 2-4: quotient, specular normal, specular colour
    cone_deg: float = 20.0          # the cone around the mirror direction whose lamps make the specular vector
    # --- step 5: the lobe f(w) = pa / (1 + (w/ps)^2) + fa*w + fs
    lobe_axis: str = "mirror"       # w from the mirror direction of the normal, or from the "specular" vector (the
                                    # paper; with lamps 15-20 deg apart its estimate is coarse: lobes come out wide)
    lobe_min_q: float = 0.5         # samples with a lower quotient (cast shadow) are left out of the lobe fit
    ps_min: float = 0.5             # degrees: the search range of the lobe's half width
    ps_max: float = 60.0
    # --- geometry
    surface_height_mm: float = 0.0  # near light: the plane the pixels' surface points are taken on
    # --- outputs
    write_quotients: bool = False   # also quotients.exr: every lamp's quotient per pixel (K channels, NaN = undefined)
    write_visibility: bool = True   # visibility.tif: every lamp's light measured over the model's, 2 bits per lamp (the
                                    # cast shadows relighting carries; ceil(K/4) bytes per pixel, 160 MB at 10 MP x 64)
    map_compression: str = "none"   # EXR compression of the float maps: "none" (noisy floats barely compress: zip
                                    # saved ~4 % and tripled the write time), "zip", "zips", "piz", "pxr24" (lossy)
    # --- tiling
    strip_pixels: int = 1 << 18     # pixels per strip read into memory (x lamps x 3 x 4 bytes)
    histogram_bins: int = 64        # quotient histogram: log-spaced bins from 0.1 to 1000

    def validate(self) -> "FitParams":
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection {self.selection!r}: choose one of {', '.join(SELECTIONS)}")
        if not 0.0 <= self.band_lo < self.band_hi <= 1.0:
            raise ValueError(f"band {self.band_lo}-{self.band_hi}: need 0 <= lo < hi <= 1")
        if not 0.0 <= self.init_rank_lo < self.init_rank_hi <= 1.0:
            raise ValueError("init_rank_lo/hi: need 0 <= lo < hi <= 1")
        if not (0.0 <= self.matte_rank_lo < self.matte_rank_hi <= 1.0 or self.matte_rank_hi == 0.0):
            raise ValueError("matte_rank_lo/hi: need 0 <= lo < hi <= 1 (or matte_rank_hi = 0: off)")
        if self.joint_lobe not in JOINT_LOBES:
            raise ValueError(f"joint_lobe {self.joint_lobe!r}: one of {', '.join(JOINT_LOBES)}")
        if self.pool not in (1, 3):
            raise ValueError(f"pool {self.pool}: 1 (per pixel) or 3 (3x3 neighbourhood)")
        if self.lobe_axis not in ("specular", "mirror"):
            raise ValueError(f"lobe_axis {self.lobe_axis!r}: 'specular' or 'mirror'")
        if not 0 < self.ps_min < self.ps_max:
            raise ValueError("ps_min/ps_max: need 0 < min < max")
        if not (0 < self.cone_deg < 90 and 0 <= self.exclude_cone_deg < 90):
            raise ValueError("cone angles must lie in (0, 90) degrees")
        if not (self.iterations >= 0 and self.converge_deg >= 0):
            raise ValueError("iterations and converge_deg: need >= 0")
        if not (self.lm_iterations >= 0 and 0.0 < self.lm_damping <= 1e3):
            raise ValueError("lm_iterations >= 0 and 0 < lm_damping <= 1000")
        if self.min_samples < 3:
            raise ValueError("min_samples: at least 3 (three unknowns)")
        if self.map_compression not in MAP_COMPRESSIONS:
            raise ValueError(f"map_compression {self.map_compression!r}: one of {', '.join(MAP_COMPRESSIONS)}")
        if self.strip_pixels < 1024:
            raise ValueError("strip_pixels: at least 1024")
        return self

    def vector(self) -> np.ndarray:
        """The numeric parameters packed for the compiled kernels (order: KERNEL_PARAMS)."""
        d = asdict(self)
        d["selection"] = SELECTIONS.index(self.selection)
        d["lobe_axis"] = 0 if self.lobe_axis == "specular" else 1
        d["joint_lobe"] = JOINT_LOBES.index(self.joint_lobe)
        return np.array([float(d[k]) for k in KERNEL_PARAMS], dtype=np.float64)

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FitParams":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown fit parameter(s): {', '.join(sorted(unknown))}")
        return cls(**d).validate()


# The selection rules the accuracy suite compares (bench/accuracy.py, its test), as FitParams overrides: the default,
# the default with the joint fit's "auto" form (docs/fitting.md), the paper's cumulative band, the plain rank band
# 10-40 % (no iteration, no lobe, no matte start, no rough diffuse term), least squares.
RULES = {"adaptive": {},
         "auto": {"joint_lobe": "auto"},
         "cumulative": {"selection": "cumulative"},
         "rank": {"selection": "adaptive", "init_rank_lo": 0.10, "init_rank_hi": 0.40, "iterations": 0,
                  "lobe_refine": 0, "gloss_gate": 1e9, "matte_rank_hi": 0, "rough_diffuse": False},
         "all": {"selection": "all"}}
PLAIN_RULES = ("cumulative", "rank", "all")

KERNEL_PARAMS = ("selection", "band_lo", "band_hi", "init_rank_lo", "init_rank_hi", "min_cos", "exclude_cone_deg",
                 "q_lo", "q_hi", "iterations", "min_samples", "dark_level", "cone_deg", "lobe_axis", "lobe_min_q",
                 "ps_min", "ps_max", "histogram_bins", "pool", "lobe_refine", "saturation", "joint_gain",
                 "lm_iterations", "gloss_gate", "converge_deg", "lm_damping", "joint_rel_max", "matte_rank_lo",
                 "matte_rank_hi", "joint_lobe", "rough_diffuse", "rough_min_tilt_deg", "lobe_peak_elev_deg")
P = {name: i for i, name in enumerate(KERNEL_PARAMS)}
