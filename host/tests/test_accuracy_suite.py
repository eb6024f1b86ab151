"""The accuracy suite in small (make bench-accuracy has all of it): reflectance the fit does not assume, rendered by
the generator's own BRDFs (dome.sim.brdf), fitted with the default rule and the plain ones. The goals: the default
never more than 0.2° worse than the best plain rule, and within 1.0° on the materials it meets it on here."""
import tempfile
from pathlib import Path

import pytest

from dome.fit import FitParams
from dome.fit.params import PLAIN_RULES, RULES
from dome.fit.pipeline import fit_stack
from dome.fit.report import truth_errors
from dome.sim import synth
from dome.sim.brdf import SUITE

MATERIALS = {m.name: m for m in SUITE}
# material: the default rule's goal (mean angular error, degrees), None where only "never worse than the plain
# rules by more than 0.2°" holds (docs/fitting.md: the suite's table); on the relief, or the mean over the shapes
# named in SHAPES (the clay: on the relief alone the plain rank band is better, over the three shapes the default
# — its matte start — is within 0.2°; without it, 0.5° worse).
GOALS = {"copper Beckmann m0.15": 1.0, "dark dielectric GGX a0.2": 1.0, "brushed steel Ward": 1.0,
         "gold GGX a0.3": None, "rough clay Oren-Nayar": None}
SHAPES = {"rough clay Oren-Nayar": (synth.Relief, synth.CapRelief, synth.SteppedRelief)}


@pytest.fixture(scope="module")
def errors(tmp_path_factory):
    root = tmp_path_factory.mktemp("accuracy")
    out = {}
    for name in GOALS:
        shapes = SHAPES.get(name, (synth.Relief,))
        for shape in shapes:
            scene = synth.Scene(camera=synth.CameraModel(width=160, height=120, field_mm=64.0), relief=shape(),
                                lobe=synth.Lobe(kind="brdf", material=MATERIALS[name]), seed=11)
            stack = synth.generate(root / f"{name}-{shape.__name__}".replace(" ", "-"), scene, name=name)
            for rule, params in RULES.items():
                with tempfile.TemporaryDirectory() as fit:
                    fit_stack(stack, fit, FitParams.from_dict(dict(params, write_visibility=False)))
                    e = truth_errors(Path(fit))["normals"]["mean"]
                    out[name, rule] = out.get((name, rule), 0.0) + e / len(shapes)
    return out


@pytest.mark.parametrize("material", list(GOALS))
def test_the_default_rule_holds_against_the_plain_rules(errors, material):
    best_plain = min(errors[material, r] for r in PLAIN_RULES)
    figures = {r: round(errors[material, r], 2) for r in RULES}
    assert errors[material, "adaptive"] <= best_plain + 0.2, figures
    if GOALS[material] is not None:
        assert errors[material, "adaptive"] <= GOALS[material], figures
