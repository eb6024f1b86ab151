"""Colour constants shared by the fit and the calibration: how linear R, G, B make one monochrome
value."""

# Rec. 709 (sRGB primaries) luminance weights of linear R, G, B: the monochrome the method's regressions fit, the
# calibration's highlight and card images, and Eq. 3's A_m and S_m.
REC709_LUMA = (0.2126, 0.7152, 0.0722)
