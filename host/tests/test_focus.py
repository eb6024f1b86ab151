"""The focus figure on a real photograph (the coin of ../shared/stacks/realrti/item9, not our renderer's): blurred
by more and more, its figure falls from the sharp original, at any brightness or contrast of the same image."""
import numpy as np
from scipy import ndimage

from dome import stack as st
from dome.focus import centre_box, sharpness
from dome.paths import realrti_stacks


def test_the_focus_figure_of_a_real_photograph_falls_with_blur_and_ignores_contrast():
    img = st.read_image(realrti_stacks() / "item9" / "image10.jpg", encoding="linear")
    figures = [sharpness(ndimage.gaussian_filter(img, (s, s, 0)) if s else img) for s in (0, 0.7, 1.5, 3)]
    assert all(a > b for a, b in zip(figures, figures[1:])), figures
    box = centre_box(img.shape[1], img.shape[0])
    assert np.isclose(sharpness(0.3 * img + 0.1, box), sharpness(img, box), rtol=1e-4)    # (gain and offset)
    assert sharpness(np.full_like(img, 0.5)) == 0.0
