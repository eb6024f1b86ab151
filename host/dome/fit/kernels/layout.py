"""The layout the fit's kernels share: the output channels of `out` (CH: name -> [lo, hi)), the histogram's
and the visibility's encodings, the compiler options, and the indices of the parameter vector `prm`
(fit.params.P), all module constants that numba compiles in."""
from __future__ import annotations

import math

import numpy as np

from ..params import P

# Output channels of `out`.
CH = {"normal": (0, 3), "albedo": (3, 6), "used": (6, 7), "normal_ls": (7, 10), "albedo_ls": (10, 11),
      "residual": (11, 12), "quotient_max": (12, 13), "specular_normal": (13, 16), "specular_angle": (16, 17),
      "specular_colour": (17, 20), "pa": (20, 21), "ps": (21, 22), "fa": (22, 23), "fs": (23, 24),
      "lobe_rms": (24, 25), "valid": (25, 26), "specular_vector": (26, 29), "lobe_axis": (29, 32),
      "ambient": (32, 35), "model": (35, 36)}
NCH = 36
# The "model" channel: which reflectance model gave the pixel's normal.
MODEL_LAMBERT, MODEL_ROUGH, MODEL_LORENTZIAN, MODEL_MICROFACET = 0.0, 1.0, 2.0, 3.0
MODEL_NAMES = ("lambert", "rough_diffuse", "lorentzian_lobe", "microfacet_lobe")
# Each group's first channel, for the kernels' stores (o[C_NORMAL + 1]: the normal's y); numba reads these
# module constants as compile-time constants.
C_NORMAL = CH["normal"][0]
C_ALBEDO = CH["albedo"][0]
C_USED = CH["used"][0]
C_NORMAL_LS = CH["normal_ls"][0]
C_ALBEDO_LS = CH["albedo_ls"][0]
C_RESIDUAL = CH["residual"][0]
C_QUOTIENT_MAX = CH["quotient_max"][0]
C_SPECULAR_NORMAL = CH["specular_normal"][0]
C_SPECULAR_ANGLE = CH["specular_angle"][0]
C_SPECULAR_COLOUR = CH["specular_colour"][0]
C_PA = CH["pa"][0]
C_PS = CH["ps"][0]
C_FA = CH["fa"][0]
C_FS = CH["fs"][0]
C_LOBE_RMS = CH["lobe_rms"][0]
C_VALID = CH["valid"][0]
C_SPECULAR_VECTOR = CH["specular_vector"][0]
C_LOBE_AXIS = CH["lobe_axis"][0]
C_AMBIENT = CH["ambient"][0]
C_MODEL = CH["model"][0]
# Per channel: the first channel of its group, and the group's width (for the kernel's group-planar stores).
CH_LO = np.array([lo for j in range(NCH) for lo, hi in CH.values() if lo <= j < hi], dtype=np.int64)
CH_N = np.array([hi - lo for j in range(NCH) for lo, hi in CH.values() if lo <= j < hi], dtype=np.int64)
HIST_LO, HIST_HI = -1.0, 3.0          # log10 of the quotient histogram's range
HIST_STRIDE = 4                       # the histogram counts the pixels in every 4th row and column
VIS_BITS = 2                          # visibility: bits per lamp (levels 0..3 = 0, 1/3, 2/3, 1 of the model's light)
VIS_PER_BYTE = 8 // VIS_BITS
VIS_TOP = (1 << VIS_BITS) - 1

DEG = 180.0 / math.pi
# Fast-math without the no-NaN / no-infinity assumptions: the kernels test for both (masked, unlit, clipped).
# With error_model="numpy" a division by zero gives inf / NaN instead of a checked exception: the checks kept
# the compiler from vectorising the sample loops, and every division here is guarded or its result tested.
FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}
# Indices into the parameter vector (compile-time constants for numba).
I_BAND_HI = P["band_hi"]
I_BAND_LO = P["band_lo"]
I_CONE_DEG = P["cone_deg"]
I_CONVERGE_DEG = P["converge_deg"]
I_DARK_LEVEL = P["dark_level"]
I_EXCLUDE_CONE_DEG = P["exclude_cone_deg"]
I_HISTOGRAM_BINS = P["histogram_bins"]
I_INIT_RANK_HI = P["init_rank_hi"]
I_INIT_RANK_LO = P["init_rank_lo"]
I_ITERATIONS = P["iterations"]
I_LOBE_AXIS = P["lobe_axis"]
I_LOBE_MIN_Q = P["lobe_min_q"]
I_LOBE_REFINE = P["lobe_refine"]
I_JOINT_GAIN = P["joint_gain"]
I_JOINT_REL_MAX = P["joint_rel_max"]
I_LM_ITERATIONS = P["lm_iterations"]
I_LM_DAMPING = P["lm_damping"]
I_GLOSS_GATE = P["gloss_gate"]
I_JOINT_LOBE = P["joint_lobe"]
I_LOBE_PEAK_ELEV_DEG = P["lobe_peak_elev_deg"]
I_ROUGH_DIFFUSE = P["rough_diffuse"]
I_ROUGH_MIN_TILT_DEG = P["rough_min_tilt_deg"]
I_MATTE_RANK_HI = P["matte_rank_hi"]
I_MATTE_RANK_LO = P["matte_rank_lo"]
I_MIN_COS = P["min_cos"]
I_MIN_SAMPLES = P["min_samples"]
I_POOL = P["pool"]
I_PS_MAX = P["ps_max"]
I_PS_MIN = P["ps_min"]
I_Q_HI = P["q_hi"]
I_Q_LO = P["q_lo"]
I_SELECTION = P["selection"]


def group_views(out: np.ndarray, nout: int, W: int) -> dict:
    """fit_strip's flat `out` as one (nout, W, channels) array per channel group of CH (views, no copy)."""
    plane = nout * W
    return {g: out[plane * lo:plane * hi].reshape(nout, W, hi - lo) for g, (lo, hi) in CH.items()}
