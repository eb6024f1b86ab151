"""Reflectance models the fit does not assume, for the accuracy suite (bench/accuracy.py): Cook-Torrance
microfacet specular with a GGX or a Beckmann distribution (Smith shadowing, Schlick Fresnel, coloured F0 for
metals), anisotropic Ward (brushed metal), Oren-Nayar and Burley rough diffuse, a clear varnish over a metal (two
lobes), a mostly diffuse plaster and limestone. Written from the models' papers, independently of the fit's kernels
(their lobe is a Lorentzian; their rough diffuse term is Oren-Nayar's qualitative model, so Burley's diffuse is here
to render rough matte surfaces by a model the fit does not assume).

Plain functions over arrays: n, l, v, t are (..., 3) unit vectors (normal, toward the light, toward the camera,
a surface tangent); each model returns pi times the BRDF, (..., 3) per RGB channel, so that a white Lambertian
surface is 1 and an image is `reflectance * max(n.l, 0) * irradiance` (the synthetic generator's convention)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GOLD_F0 = (1.00, 0.78, 0.34)      # metals' normal-incidence reflectance, linear sRGB (approximate)
COPPER_F0 = (0.95, 0.64, 0.54)
SILVER_F0 = (0.95, 0.93, 0.88)
DIELECTRIC_F0 = (0.04, 0.04, 0.04)
WORN_GOLD = (0.12, 0.09, 0.04)    # the diffuse of a worn, slightly corroded metal (a polished one has next to none)


def _dot(a, b):
    return np.clip(np.einsum("...k,...k->...", a, b), 0.0, 1.0)


def _half(l, v):
    h = l + v
    return h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-12)


def schlick(f0, cos_vh):
    """Schlick's Fresnel: (..., 3)."""
    return np.asarray(f0) + (1.0 - np.asarray(f0)) * ((1.0 - cos_vh) ** 5)[..., None]


def ggx_d(nh, alpha):
    a2 = alpha * alpha
    return a2 / (np.pi * (nh * nh * (a2 - 1.0) + 1.0) ** 2)


def ggx_g1(nx, alpha):
    """Smith's masking for GGX (Walter et al. 2007)."""
    a2 = alpha * alpha
    return 2.0 * nx / np.maximum(nx + np.sqrt(a2 + (1.0 - a2) * nx * nx), 1e-12)


def beckmann_d(nh, m):
    c2 = np.maximum(nh * nh, 1e-12)
    return np.exp(-(1.0 - c2) / (c2 * m * m)) / (np.pi * m * m * c2 * c2)


def beckmann_g1(nx, m):
    """Smith's masking for Beckmann, Walter's rational approximation."""
    c = nx / np.maximum(m * np.sqrt(np.maximum(1.0 - nx * nx, 1e-12)), 1e-12)
    g = (3.535 * c + 2.181 * c * c) / (1.0 + 2.276 * c + 2.577 * c * c)
    return np.where(c < 1.6, g, 1.0)


def microfacet(n, l, v, alpha, f0, distribution="ggx"):
    """pi * Cook-Torrance specular D G F / (4 n.l n.v), (..., 3)."""
    h = _half(l, v)
    nl, nv, nh, vh = _dot(n, l), _dot(n, v), _dot(n, h), _dot(v, h)
    if distribution == "ggx":
        d, g = ggx_d(nh, alpha), ggx_g1(nl, alpha) * ggx_g1(nv, alpha)
    else:
        d, g = beckmann_d(nh, alpha), beckmann_g1(nl, alpha) * beckmann_g1(nv, alpha)
    spec = np.pi * d * g / np.maximum(4.0 * nl * nv, 1e-6)
    return schlick(f0, vh) * np.where((nl > 0) & (nv > 0), spec, 0.0)[..., None]


def ward(n, l, v, t, alpha_x, alpha_y, rho_s):
    """pi * anisotropic Ward (1992) specular, its tangent t along the brushing (alpha_x across it is wider or
    narrower than alpha_y along it), (..., 3)."""
    t = t - np.einsum("...k,...k->...", t, n)[..., None] * n
    t = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    b = np.cross(n, t)
    h = _half(l, v)
    nl, nv, nh = _dot(n, l), _dot(n, v), np.maximum(_dot(n, h), 1e-6)
    e = -((np.einsum("...k,...k->...", h, t) / alpha_x) ** 2 + (np.einsum("...k,...k->...", h, b) / alpha_y) ** 2
          ) / (nh * nh)
    f = np.exp(e) / (4.0 * alpha_x * alpha_y * np.sqrt(np.maximum(nl * nv, 1e-12)))
    return np.asarray(rho_s) * np.where((nl > 0) & (nv > 0), f, 0.0)[..., None]


def oren_nayar(n, l, v, albedo, sigma_deg):
    """pi * Oren-Nayar (1994, the qualitative model) rough diffuse, (..., 3)."""
    s2 = np.radians(sigma_deg) ** 2
    a, b = 1.0 - 0.5 * s2 / (s2 + 0.33), 0.45 * s2 / (s2 + 0.09)
    nl, nv = _dot(n, l), _dot(n, v)
    ti, tr = np.arccos(nl), np.arccos(nv)
    lp = l - nl[..., None] * n
    vp = v - nv[..., None] * n
    norm = np.linalg.norm(lp, axis=-1) * np.linalg.norm(vp, axis=-1)
    cos_phi = np.where(norm > 1e-9, np.einsum("...k,...k->...", lp, vp) / np.maximum(norm, 1e-12), 0.0)
    alpha, beta = np.maximum(ti, tr), np.minimum(ti, tr)
    f = a + b * np.maximum(cos_phi, 0.0) * np.sin(alpha) * np.tan(beta)
    return np.asarray(albedo) * f[..., None]


def burley(n, l, v, albedo, roughness):
    """pi * Burley's diffuse (the Disney BRDF, 2012): Lambert with a retro-reflective rise toward grazing light and
    view on rough surfaces (a darkening on smooth ones), a model the fit's rough diffuse term is not, (..., 3)."""
    nl, nv, lh = _dot(n, l), _dot(n, v), _dot(l, _half(l, v))
    fd90 = 0.5 + 2.0 * roughness * lh * lh
    f = (1.0 + (fd90 - 1.0) * (1.0 - nl) ** 5) * (1.0 + (fd90 - 1.0) * (1.0 - nv) ** 5)
    return np.asarray(albedo) * f[..., None]


@dataclass(frozen=True)
class Material:
    """One material of the suite: a diffuse part (Lambertian, Oren-Nayar with sigma_deg, or Burley's with
    burley_roughness) and a specular part."""

    name: str
    albedo: tuple = (0.0, 0.0, 0.0)        # diffuse albedo (metals: none)
    sigma_deg: float = 0.0                 # Oren-Nayar roughness of the diffuse part (0: Lambertian)
    burley_roughness: float = 0.0          # > 0: Burley's diffuse with this roughness instead
    specular: str = "ggx"                  # "ggx", "beckmann", "ward", "varnish" or "none"
    alpha: float = 0.2                     # microfacet roughness (GGX alpha, Beckmann m); varnish: the metal's
    f0: tuple = DIELECTRIC_F0
    alpha_y: float = 0.0                   # ward: roughness along the brushing
    coat_alpha: float = 0.05               # varnish: the clear coat's roughness (F0 0.04)

    def reflectance(self, n, l, v, t) -> np.ndarray:
        """pi * BRDF, (..., 3)."""
        if self.burley_roughness > 0:
            diffuse = burley(n, l, v, self.albedo, self.burley_roughness)
        elif self.sigma_deg > 0:
            diffuse = oren_nayar(n, l, v, self.albedo, self.sigma_deg)
        else:
            diffuse = np.broadcast_to(np.asarray(self.albedo, float), n.shape).copy()
        if self.specular == "none":
            return diffuse
        if self.specular == "ward":
            return diffuse + ward(n, l, v, t, self.alpha, self.alpha_y, self.f0)
        if self.specular == "varnish":      # a clear coat over a metal: what the coat lets through reaches the metal
            coat = microfacet(n, l, v, self.coat_alpha, DIELECTRIC_F0)
            through = (1.0 - schlick(DIELECTRIC_F0, _dot(n, l))) * (1.0 - schlick(DIELECTRIC_F0, _dot(n, v)))
            return coat + through * (diffuse + microfacet(n, l, v, self.alpha, self.f0))
        return diffuse + microfacet(n, l, v, self.alpha, self.f0, self.specular)


SUITE: tuple[Material, ...] = (
    Material("gold GGX a0.1", specular="ggx", alpha=0.1, f0=GOLD_F0, albedo=WORN_GOLD),
    Material("gold GGX a0.3", specular="ggx", alpha=0.3, f0=GOLD_F0, albedo=WORN_GOLD),
    Material("copper Beckmann m0.15", specular="beckmann", alpha=0.15, f0=COPPER_F0, albedo=(0.12, 0.07, 0.05)),
    Material("silver GGX a0.05", specular="ggx", alpha=0.05, f0=SILVER_F0, albedo=(0.10, 0.10, 0.10)),
    Material("dark dielectric GGX a0.2", specular="ggx", alpha=0.2, f0=DIELECTRIC_F0, albedo=(0.12, 0.11, 0.10)),
    Material("brushed steel Ward", specular="ward", alpha=0.08, alpha_y=0.3, f0=(0.5, 0.5, 0.5),
             albedo=(0.10, 0.10, 0.10)),
    Material("varnished bronze", specular="varnish", alpha=0.25, f0=COPPER_F0, albedo=(0.10, 0.07, 0.04)),
    Material("rough clay Oren-Nayar", sigma_deg=30.0, specular="none", albedo=(0.55, 0.40, 0.30)),
    Material("plaster", sigma_deg=15.0, specular="ggx", alpha=0.5, f0=(0.02, 0.02, 0.02), albedo=(0.80, 0.78, 0.74)),
    Material("terracotta Burley", burley_roughness=1.0, specular="none", albedo=(0.50, 0.28, 0.18)),
    Material("limestone Burley", burley_roughness=0.6, specular="ggx", alpha=0.6, f0=(0.03, 0.03, 0.03),
             albedo=(0.70, 0.66, 0.58)),
)
