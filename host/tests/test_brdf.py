"""The accuracy suite's reflectance models (dome.sim.brdf) against the properties their papers give them: the
microfacet distributions integrate to one over the projected hemisphere, every material is reciprocal, Oren-Nayar
at zero roughness is Lambert, Schlick's Fresnel is F0 head-on and 1 at grazing, and a white Lambertian is 1."""
import numpy as np
import pytest

from dome.sim import brdf


def _hemisphere(n_theta=400, n_phi=200):
    t = (np.arange(n_theta) + 0.5) / n_theta * np.pi / 2
    p = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    T, P = np.meshgrid(t, p, indexing="ij")
    dirs = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1)
    dw = np.sin(T) * (np.pi / 2 / n_theta) * (2 * np.pi / n_phi)
    return dirs, dw


@pytest.mark.parametrize("alpha", [0.05, 0.2, 0.5])
def test_microfacet_distributions_integrate_to_one_over_the_projected_hemisphere(alpha):
    h, dw = _hemisphere()
    nh = h[..., 2]
    assert (brdf.ggx_d(nh, alpha) * nh * dw).sum() == pytest.approx(1.0, abs=0.01)
    assert (brdf.beckmann_d(nh, alpha) * nh * dw).sum() == pytest.approx(1.0, abs=0.01)


def test_every_material_of_the_suite_is_reciprocal_and_non_negative():
    rng = np.random.default_rng(2)
    n = np.array([0.0, 0.0, 1.0])
    a = rng.normal(size=(500, 3))
    b = rng.normal(size=(500, 3))
    a[:, 2], b[:, 2] = np.abs(a[:, 2]), np.abs(b[:, 2])
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    N = np.broadcast_to(n, a.shape)
    T = np.broadcast_to([1.0, 0.0, 0.0], a.shape)
    for m in brdf.SUITE:
        ab, ba = m.reflectance(N, a, b, T), m.reflectance(N, b, a, T)
        assert (ab >= 0).all() and np.allclose(ab, ba, rtol=1e-6, atol=1e-9), m.name


def test_lambert_oren_nayar_and_schlick_limits():
    n = np.array([[0.0, 0.0, 1.0]])
    l = np.array([[0.6, 0.0, 0.8]])
    v = np.array([[-0.3, 0.4, np.sqrt(1 - 0.25)]])
    white = brdf.Material("white", albedo=(1, 1, 1), specular="none")
    assert np.allclose(white.reflectance(n, l, v, n), 1.0)
    assert np.allclose(brdf.oren_nayar(n, l, v, (0.5, 0.5, 0.5), 0.0), 0.5)
    assert np.allclose(brdf.oren_nayar(n, l, v, (1, 1, 1), 30.0), brdf.oren_nayar(n, v, l, (1, 1, 1), 30.0))
    assert np.allclose(brdf.schlick(brdf.GOLD_F0, np.array([1.0])), brdf.GOLD_F0)
    assert np.allclose(brdf.schlick(brdf.GOLD_F0, np.array([0.0])), 1.0)


def test_a_rough_metal_s_lobe_is_wider_than_a_polished_one_s():
    """Along the mirror plane, the light a GGX metal sends 20 degrees off the mirror direction, against at it:
    more for the rougher one (the suite's materials span the range the fit must cope with)."""
    n, v = np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 1.0]])

    def at(deg, alpha):
        t = np.radians(deg / 2)      # the half vector moves half as far as the mirror direction
        l = np.array([[np.sin(2 * t), 0.0, np.cos(2 * t)]])
        return brdf.microfacet(n, l, v, alpha, brdf.GOLD_F0)[0, 1]

    assert at(20, 0.3) / at(0, 0.3) > 10 * at(20, 0.05) / at(0, 0.05)
