"""Photometric fitting: normals, albedo, specular quotient, specular normal and colour, the Lorentzian lobe,
relighting and flyover video (the method of MacDonald et al., "Modelling the appearance of heritage metallic
surfaces", with an adaptive sample selection)."""
from .params import FitParams
from .pipeline import FitResult, fit_stack, read_map
from .strips import FitError

__all__ = ["FitParams", "FitResult", "fit_stack", "read_map", "FitError"]
