"""The matcher on real images: the Middlebury 2014 Motorcycle pair with its ground-truth
disparity (shipped inside scikit-image, quarter resolution, 741 x 500, disparities 7-70 px).

The project's matcher at its default settings, with only the disparity search moved to the
pair's range (0-64 px instead of 16-112 px), must be at least as accurate as plain OpenCV SGBM
with OpenCV's documented typical parameters, and keep at least 80 % of the pixels."""
import dataclasses

import cv2
import numpy as np
import pytest
import skimage.data as skdata

from perception.stereo import StereoMatcher, StereoParams


@pytest.fixture(scope="module")
def motorcycle():
    left, right, gt = skdata.stereo_motorcycle()
    return left, right, gt


def score(disp, gt):
    valid = np.isfinite(gt)
    ok = valid & np.isfinite(disp)
    err = np.abs(disp[ok] - gt[ok])
    return ok.sum() / valid.sum(), float(np.mean(err > 1)), float(np.mean(err > 2))


def plain_sgbm(left_rgb, right_rgb):
    """cv2.StereoSGBM as OpenCV documents it: P1 = 8 cn bs^2, P2 = 32 cn bs^2 on the colour pair."""
    bs, cn = 5, 3
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=64, blockSize=bs,
                                 P1=8 * cn * bs * bs, P2=32 * cn * bs * bs, disp12MaxDiff=1,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=32)
    raw = sgbm.compute(np.ascontiguousarray(left_rgb[..., ::-1]),
                       np.ascontiguousarray(right_rgb[..., ::-1]))
    d = raw.astype(np.float32) / 16.0
    d[raw < 0] = np.nan
    return d


def test_default_matcher_on_motorcycle_is_denser_than_80pct_and_no_worse_than_plain_sgbm(motorcycle):
    left, right, gt = motorcycle
    dens0, bad1_0, bad2_0 = score(plain_sgbm(left, right), gt)
    p = dataclasses.replace(StereoParams(), min_disparity=0, num_disparities=64)
    grey = [cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) for a in (left, right)]
    dens, bad1, bad2 = score(StereoMatcher(p).disparity(*grey), gt)
    assert 0.85 < dens0 < 0.9 and 0.07 < bad1_0 < 0.11       # the reference is what it was
    assert dens >= 0.80
    assert bad1 <= bad1_0 and bad2 <= bad2_0
    # the texture mask (3 grey levels) removes mostly correct pixels: denser without it
    textured = StereoMatcher(dataclasses.replace(p, texture_min_std=3.0)).disparity(*grey)
    dens_t, bad1_t, _ = score(textured, gt)
    assert dens_t < dens - 0.1 and bad1_t > bad1 - 0.02
