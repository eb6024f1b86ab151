"""The accuracy suite in small (make bench-accuracy has all of it): reflectance the fit does not assume, rendered by
the generator's own BRDFs (dome.sim.brdf), fitted with the default rule and the plain ones. The goals: the default
never more than 0.2° worse than the best plain rule, and within 1.0° on the materials it meets it on here; the
joint fit's microfacet form and the rough diffuse term each where they serve."""
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest

from dome import stack as st
from dome.fit import FitParams
from dome.fit.params import PLAIN_RULES, RULES
from dome.fit.pipeline import fit_stack
from dome.fit.report import MODEL_COLOURS, read_map, truth_errors, write_report
from dome.sim import synth
from dome.sim.brdf import SUITE

MATERIALS = {m.name: m for m in SUITE}
THREE = (synth.Relief, synth.CapRelief, synth.SteppedRelief)
# material: the default rule's goal (mean angular error, degrees), None where only "never worse than the plain
# rules by more than 0.2°" holds (docs/fitting.md: the suite's table); on the relief, or the mean over the shapes
# named in SHAPES. The clay needs the rough diffuse term (2.5° without it: its cap's steep sides lean toward the
# camera); the Burley terracotta is a rough matte surface that term does not model.
GOALS = {"copper Beckmann m0.15": 1.0, "dark dielectric GGX a0.2": 1.0, "brushed steel Ward": 1.0,
         "gold GGX a0.3": None, "rough clay Oren-Nayar": 1.0, "terracotta Burley": 1.0}
SHAPES = {"rough clay Oren-Nayar": THREE, "terracotta Burley": THREE}


def render(root: Path, name: str, shape):
    scene = synth.Scene(camera=synth.CameraModel(width=160, height=120, field_mm=64.0), relief=shape(),
                        lobe=synth.Lobe(kind="brdf", material=MATERIALS[name]), seed=11)
    return synth.generate(root / f"{name}-{shape.__name__}".replace(" ", "-"), scene, name=name)


def mean_error(stack, params: dict) -> float:
    with tempfile.TemporaryDirectory() as fit:
        fit_stack(stack, fit, FitParams.from_dict(dict(params, write_visibility=False)))
        return truth_errors(Path(fit))["normals"]["mean"]


@pytest.fixture(scope="module")
def errors(tmp_path_factory):
    root = tmp_path_factory.mktemp("accuracy")
    out = {}
    for name in GOALS:
        shapes = SHAPES.get(name, (synth.Relief,))
        for shape in shapes:
            stack = render(root, name, shape)
            for rule in ("adaptive", *PLAIN_RULES):
                out[name, rule] = out.get((name, rule), 0.0) + mean_error(stack, RULES[rule]) / len(shapes)
    return out


@pytest.mark.parametrize("material", list(GOALS))
def test_the_default_rule_holds_against_the_plain_rules(errors, material):
    best_plain = min(errors[material, r] for r in PLAIN_RULES)
    figures = {r: round(errors[material, r], 2) for r in ("adaptive", *PLAIN_RULES)}
    assert errors[material, "adaptive"] <= best_plain + 0.2, figures
    if GOALS[material] is not None:
        assert errors[material, "adaptive"] <= GOALS[material], figures


def test_the_microfacet_form_suits_a_polished_metal(tmp_path):
    # Polished silver (GGX alpha 0.05): its lobe's tail falls as w^-4 and is not weighted by l.n, as the
    # Lorentzian's is; the joint fit in the microfacet form follows it and bends the normal less, alone, chosen
    # per pixel by its residuals ("best") or where the lobe's peak is in view ("auto").
    stack = render(tmp_path, "silver GGX a0.05", synth.Relief)
    lorentzian = mean_error(stack, {"joint_lobe": "lorentzian"})
    for form in ("microfacet", "best", "auto"):
        e = mean_error(stack, {"joint_lobe": form})
        assert e < lorentzian - 0.3, (form, e, lorentzian)


def test_a_rough_matte_slope_takes_the_rough_diffuse_model(tmp_path):
    # Rough clay on the spherical cap: its slopes lean toward the camera under Lambert's law; the rough diffuse
    # model takes most of its pixels (the model map says which, fit.json their shares) and its normals are better.
    stack = render(tmp_path, "rough clay Oren-Nayar", synth.CapRelief)
    shares, errors = {}, {}
    for on in (True, False):
        with tempfile.TemporaryDirectory() as fit:
            fit_stack(stack, fit, FitParams(rough_diffuse=on, write_visibility=False))
            shares[on] = json.loads((Path(fit) / "fit.json").read_text())["stats"]["models"]
            model = model_map_index(Path(fit))
            model = model[model >= 0]
            assert set(np.unique(model)) <= {0.0, 1.0, 2.0, 3.0}
            assert abs((model == 1.0).mean() - shares[on]["rough_diffuse"]) < 0.02, shares
            errors[on] = truth_errors(Path(fit))["normals"]["mean"]
            if on:
                # the report shows it: the model map's picture (rough diffuse in ochre) and the shares
                page = write_report(Path(fit)).read_text()
                assert "model.png" in page and "rough diffuse (ochre)" in page
                picture = st.read_image(Path(fit) / "model.png", encoding="linear")
                assert np.allclose(picture[model_map_index(Path(fit)) == 1.0][:, :3], MODEL_COLOURS[1], atol=1e-3)
    assert shares[True]["rough_diffuse"] > 0.3 and shares[False]["rough_diffuse"] == 0.0, shares
    assert errors[True] < errors[False] - 1.0, errors


def model_map_index(fit: Path) -> np.ndarray:
    """The model map, with the pixels not fitted at -1."""
    valid = read_map(fit, "valid.png")[..., 0] > 0.5
    return np.where(valid, read_map(fit, "model.exr")[..., 0], -1.0)
