"""A lamp's position from its reflected rays (dome.calibration.solve): the shell prior holds the direction the rays
fix poorly, and is left out for a lamp its rays put clearly off the shell (a flash unit mounted deeper)."""
import importlib

import numpy as np
import pytest

from dome.calibration.solve import SHELL_SIGMA_MM, solve_lamp

BALLS = np.array([[-60.0, -45, 12.7], [60, -45, 12.7], [-60, 45, 12.7], [60, 45, 12.7]])   # 1-inch balls, mm
RADIUS = 520.0


def _rays(lamp, sigma_mm, rng):
    """Each ball's reflected ray toward `lamp`, passing it at about sigma_mm (the glints' error)."""
    P, D = [], []
    for c in BALLS:
        p = c + 12.7 * (lamp - c) / np.linalg.norm(lamp - c)
        d = lamp - p
        d = d / np.linalg.norm(d) + rng.normal(0, sigma_mm / np.linalg.norm(lamp - p), 3)
        P.append(p)
        D.append(d / np.linalg.norm(d))
    return np.array(P), np.array(D), np.full(len(BALLS), sigma_mm)


def _lamp(offset_mm, elevation_deg, azimuth_deg):
    e, a = np.radians(elevation_deg), np.radians(azimuth_deg)
    return (RADIUS + offset_mm) * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _solve(lamp, rng, sigma_mm=0.3):
    P, D, S = _rays(lamp, sigma_mm, rng)
    return solve_lamp(P, D, RADIUS, SHELL_SIGMA_MM, ray_sigmas_mm=S, start=lamp / np.linalg.norm(lamp) * RADIUS)


def test_lamps_on_the_shell_keep_the_prior_and_none_is_called_off_it():
    rng = np.random.default_rng(3)
    sols = [(_solve(lamp, rng), lamp) for lamp in (_lamp(rng.uniform(-1.5, 1.5), el, rng.uniform(0, 360))
                                                  for el in (15, 30, 45, 60, 75) for _ in range(40))]
    assert all(s.off_shell_mm is None for s, _ in sols)
    err = np.array([np.linalg.norm(s.position_mm - lamp) for s, lamp in sols])
    assert np.sqrt((err ** 2).mean()) < 1.0


@pytest.mark.parametrize("offset", [-15.0, 15.0])
def test_a_lamp_mounted_off_the_shell_is_placed_by_its_rays_and_said(offset):
    rng = np.random.default_rng(4)
    for el in (20, 45, 70):
        lamp = _lamp(offset, el, 30.0 + el)
        s = _solve(lamp, rng)
        assert s.off_shell_mm is not None and abs(s.off_shell_mm - offset) < 3.0, (el, s.off_shell_mm)
        assert np.linalg.norm(s.position_mm - lamp) < 3.0                     # (the prior would leave ~15 mm)
        assert np.linalg.norm(s.position_mm - lamp) < s.bound95_mm
    calibrate = importlib.import_module("dome.calibration.calibrate")        # (the module, not its function)
    P, D, S = _rays(lamp, 0.3, rng)
    r = calibrate._solve_one(7, [(i, (p, d, sg)) for i, (p, d, sg) in enumerate(zip(P, D, S))],
                             _lamp(0, 70, 100), RADIUS, SHELL_SIGMA_MM, 3.0, "nominal")
    where = "outside" if offset > 0 else "inside"
    assert r.ok and f"mm {where} the dome shell" in r.message and "placed by its rays alone" in r.message
