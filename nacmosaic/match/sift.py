"""OpenCV SIFT with Lowe's ratio test: the classical baseline matcher."""

from __future__ import annotations

import time

import cv2
import numpy as np

from nacmosaic.match.base import Matches, MatcherBase, check_options, register_matcher, to_uint8


class SiftMatcher(MatcherBase):
    """SIFT keypoints (OpenCV) matched by nearest neighbour with a ratio test.

    ``max_keypoints``: cap per image (strongest kept). ``ratio``: Lowe's ratio threshold.
    Confidence is ``1 - d1/d2`` rescaled so the ratio threshold maps to 0 and a perfect match to 1.
    """

    name = "sift"

    def __init__(self, max_keypoints: int = 8000, ratio: float = 0.8, mutual: bool = True) -> None:
        self.max_keypoints = int(max_keypoints)
        self.ratio = float(ratio)
        self.mutual = bool(mutual)

    def _detect(self, image: np.ndarray, mask: np.ndarray | None):
        img8 = to_uint8(image, mask)
        cv_mask = None if mask is None else (np.asarray(mask, bool).astype(np.uint8) * 255)
        sift = cv2.SIFT_create(nfeatures=self.max_keypoints)
        kps, desc = sift.detectAndCompute(img8, cv_mask)
        pts = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
        return pts, desc

    def match(self, image0, image1, mask0=None, mask1=None) -> Matches:
        t0 = time.perf_counter()
        pts0, d0 = self._detect(image0, mask0)
        pts1, d1 = self._detect(image1, mask1)
        info = {"keypoints0": len(pts0), "keypoints1": len(pts1)}
        if d0 is None or d1 is None or len(pts0) < 2 or len(pts1) < 2:
            return Matches.empty(**info, seconds=time.perf_counter() - t0)
        matcher = cv2.BFMatcher(cv2.NORM_L2)
        knn = matcher.knnMatch(d0, d1, k=2)
        i0, i1, conf = [], [], []
        for pair in knn:
            if len(pair) < 2:
                continue
            best, second = pair
            if second.distance <= 0 or best.distance >= self.ratio * second.distance:
                continue
            i0.append(best.queryIdx)
            i1.append(best.trainIdx)
            conf.append(1.0 - (best.distance / second.distance) / self.ratio)
        i0, i1, conf = np.array(i0, int), np.array(i1, int), np.array(conf, float)
        if self.mutual and len(i0):
            back = matcher.match(d1, d0)
            reverse = np.full(len(pts1), -1)
            for m in back:
                reverse[m.queryIdx] = m.trainIdx
            keep = reverse[i1] == i0
            i0, i1, conf = i0[keep], i1[keep], conf[keep]
        info["seconds"] = time.perf_counter() - t0
        return Matches(pts0[i0], pts1[i1], np.clip(conf, 0, 1), info)


#: the keyword arguments the ``sift`` factory takes
SIFT_OPTIONS = ("max_keypoints", "ratio", "mutual")


@register_matcher("sift")
def _make_sift(**options) -> SiftMatcher:
    check_options("sift", options, SIFT_OPTIONS)
    return SiftMatcher(**options)
