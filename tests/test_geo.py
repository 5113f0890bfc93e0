import numpy as np
from affine import Affine

from nacbase.geo import map_to_pixel_centre, pixel_centre_to_map


def test_pixel_centre_convention_and_round_trip():
    t = Affine(2.0, 0.0, 1000.0, 0.0, -2.0, 5000.0)
    # the centre of the top-left pixel is half a pixel in from the corner
    np.testing.assert_allclose(pixel_centre_to_map(t, [[0, 0]]), [[1001.0, 4999.0]])
    pts = np.array([[0.0, 0.0], [10.25, 3.5], [-0.5, -0.5]])
    np.testing.assert_allclose(map_to_pixel_centre(t, pixel_centre_to_map(t, pts)), pts, atol=1e-9)
    np.testing.assert_allclose(pixel_centre_to_map(t, [[-0.5, -0.5]]), [[1000.0, 5000.0]])
