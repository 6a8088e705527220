"""Point matching along epipolar lines by normalised cross-correlation (NCC).

For each left pixel, the matcher looks along its epipolar line in the right image for the window that
correlates best with the window around the left pixel (zero-mean NCC, the seeds' pole-diameter
method), refines the peak to sub-pixel precision, and refuses (NaN) a match it cannot trust.

How it works, for a rig of any kind (unrectified, distorted):

1. Both images are rectified once per call (``cv2.stereoRectify`` rotations, one common focal length,
   principal points chosen so that the image centres barely move). A rig that is already rectified
   and undistorted (Middlebury: ``R = I``, ``D = 0``, equal ``f`` and ``cy``) is used as it is, with no
   resampling.
2. The left pixel is mapped into the rectified left image (exact, through the distortion model).
   The search range along the row comes from the depth range (``min_depth`` .. ``max_depth``), cut
   to the image.
3. The integer match (``aggregation="sgm"``, the default): 9x7 census codes of the lightly smoothed
   rectified images, Hamming costs, and Hirschmüller's (2008) semi-global aggregation along the 8
   straight paths that end at the point (``path_length`` pixels each: for one pixel the recursion
   only needs the costs along its own paths, so no dense cost volume is built); the least aggregated
   cost wins. ``aggregation="none"`` instead takes the best NCC of the left window against every
   right window of the row (the seeds' method; ``slant`` and ``symmetric`` re-score its peaks).
4. Sub-pixel: a parabola through the costs, then Gauss-Newton on the continuous shift (and, with
   ``refine_slopes``, the disparity's two slopes across the window; with ``refine_vertical`` a
   vertical offset of the right window, against rows that the rectification left a fraction of a
   pixel apart) that maximise the zero-mean NCC, with the window's pixels weighted by their colour
   likeness to the centre pixel and their distance from it (adaptive support weights, Yoon & Kweon
   2006; ``support="box"`` gives plain weights). With aggregation the weights are iteratively
   re-computed: symmetric (times the right pixel's colour likeness to the right window's centre) and
   robust (Tukey's biweight of each pixel's residual, ``robust``), so that a foreground edge or a
   highlight that covers part of one window only loses its weight; the refinement also starts 1 px
   either side of the parabola and from the own minimum of each aggregation path that disagrees with
   the sum (kept when its NCC is ``switch_margin`` higher). The score is that NCC.
5. Refusals, each with a reason code (:class:`Refusal`): window off the image or outside the valid
   rectified area; flat texture (window standard deviation below ``min_texture`` of full scale);
   NCC below ``min_score``; an ambiguous second candidate (aggregated cost ratio ``best / second >
   max_ambiguity``, or its NCC within ``min_margin`` of the match's; without aggregation
   ``(1 - best) / (1 - second) > max_ambiguity`` on NCC peaks); a failed left-right check (the right
   pixel, matched back along the left row over the whole range, lands more than ``lr_tolerance``
   pixels from where it started; with aggregation also the refined right window, refined back into
   the left image, more than ``lr_subpixel`` pixels away); a refinement that wanders more than 1 px.
6. The rectified right position is mapped back to the original right image through the right
   camera's distortion model.

Frames and units: pixels ``[u, v]`` = ``[column, row]`` of the original images; depths in metres.
"""
from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from polenet.stereo.rig import StereoRig
from polenet.stereo.triangulate import _as_points, undistort_points

__all__ = ["StereoMatcher", "MatchResult", "Refusal", "match_points"]

log = logging.getLogger(__name__)

#: half width and half height of the census window (9 x 7, 62 bits: libSGM's and Spangenberg et al.'s)
_CENSUS_HALF = (4, 3)


class Refusal(enum.IntEnum):
    """Why a point got no match (``MatchResult.reason``)."""

    OK = 0
    NOT_FINITE = 1  #: the left pixel is NaN or infinite
    OFF_IMAGE = 2  #: the left window, or every right window of the search range, is off the image
    FLAT = 3  #: the left window has too little texture
    LOW_SCORE = 4  #: the best correlation is below ``min_score``
    AMBIGUOUS = 5  #: a second peak along the row is nearly as good
    LEFT_RIGHT = 6  #: the left-right consistency check failed
    REFINEMENT = 7  #: the sub-pixel refinement did not converge near the integer peak


@dataclass(frozen=True)
class MatchResult:
    """Everything :meth:`StereoMatcher.match_detailed` knows about each point.

    Attributes:
        right_uv: (N, 2) float64 right pixels in the original right image; NaN where refused.
        score: (N,) float64 NCC at the refined peak, in [-1, 1]; NaN where refused.
        reason: (N,) uint8 :class:`Refusal` codes; 0 where matched.
        disparity: (N,) float64 rectified disparity ``u_left - u_right`` in the matcher's rectified
            frame, pixels; NaN where refused.
        second: (N,) float64 NCC of the second-best peak along the row (NaN when there is none); with
            ``aggregation="sgm"`` the NCC at the second-best local minimum of the aggregated cost.
        ambiguity: (N,) float64 the cost ratio of the ambiguity test, best / second (``aggregation="sgm"``:
            aggregated costs; ``"none"``: ``(1 - best NCC) / (1 - second NCC)``); 0 when there is no
            second candidate, NaN where the test was not reached.
        path_agreement: (N,) float64, ``aggregation="sgm"`` only: how many of the 8 aggregation paths have
            their own minimum within 1 px of the summed cost's (8 on a plain surface; few near a depth
            edge, where the paths from either side disagree); NaN where not reached, None without
            aggregation.
    """

    right_uv: np.ndarray
    score: np.ndarray
    reason: np.ndarray
    disparity: np.ndarray
    second: np.ndarray
    ambiguity: np.ndarray | None = None
    path_agreement: np.ndarray | None = None

    @property
    def matched(self) -> np.ndarray:
        """(N,) bool, True where a match was accepted."""
        return self.reason == Refusal.OK


def _is_colour(image: object) -> bool:
    return isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[2] in (3, 4)


def _to_float(image: np.ndarray, name: str, colour: bool) -> tuple[np.ndarray, float]:
    """(H, W) float32 grey or (H, W, 3) float32 BGR (raw values) and the image's full-scale value."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name} must be a NumPy array, got {type(image).__name__}")
    if image.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        raise ValueError(f"{name} has pixel type {image.dtype}; uint8, uint16 or float images only")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        src = image if image.dtype != np.float64 else image.astype(np.float32)
        if image.shape[2] == 4:
            src = cv2.cvtColor(src, cv2.COLOR_BGRA2BGR)
        image = src if colour else cv2.cvtColor(src, cv2.COLOR_BGR2GRAY)
    elif image.ndim != 2:
        raise ValueError(f"{name} of shape {image.shape} is not a grey (H, W) or BGR (H, W, 3) image")
    if image.dtype == np.uint8:
        full = 255.0
    elif image.dtype == np.uint16:
        peak = int(image.max()) if image.size else 0
        full = next((float(2**b - 1) for b in (10, 12, 16) if peak <= 2**b - 1), 65535.0)
    else:
        full = 1.0
    return np.ascontiguousarray(image, dtype=np.float32), full


class StereoMatcher:
    """NCC matcher for one rig; build once, call :meth:`match` for every pair.

    Args:
        rig: the calibrated rig (side-by-side cameras: the baseline mostly along x).
        window: side of the square correlation window, pixels (odd, >= 3).
        min_depth, max_depth: depth range searched, metres (``max_depth`` may be ``inf``).
        min_texture: refuse windows whose grey standard deviation is below this fraction of full
            scale (0.01 = 2.55 grey levels in an 8-bit image).
        min_score: refuse a best correlation below this.
        max_ambiguity: refuse when the cost ratio best / second candidate exceeds this (aggregated
            costs with ``aggregation="sgm"``, ``(1 - best NCC) / (1 - second NCC)`` without; 0 = never
            accept, 1 = never refuse on ambiguity).
        min_margin: also refuse when the match's NCC beats the second candidate's by less than this
            (the copies of a repeated pattern pass a ratio test on noise alone).
        lr_tolerance: pixels; the right window matched back along the left row must land this close.
        refine_iterations: Gauss-Newton steps of the sub-pixel refinement (0 = parabola only).
        support: ``"adaptive"`` weighs each window pixel by its colour likeness to the centre pixel
            and its distance from it (adaptive support weights, Yoon & Kweon 2006: a window that
            straddles a depth edge is dominated by the centre's surface), ``"box"`` weighs all
            pixels alike (plain zero-mean NCC, ``cv2.TM_CCOEFF_NORMED``).
        gamma_colour: colour scale of the adaptive weights, grey levels of 255 (mean absolute
            difference over the BGR channels, or the grey difference).
        gamma_space: distance scale of the adaptive weights, pixels (default: the window's side).
        slant: re-score the best few peaks of the row with sheared windows (the disparity changing
            by -0.3 .. 0.3 px per row, as on a floor or a tilted surface) and keep the best; about
            four times slower, see docs/stereo.md for what it gains.
        symmetric: with adaptive support, re-score the best few peaks of the row with symmetric
            weights (left weights times the right window's own colour weights); on skimage's Motorcycle
            +1 % matched at the same precision for 3.6 times the CPU time, hence off by default.
            ``slant`` and ``symmetric`` apply to ``aggregation="none"`` only.
        aggregation: ``"sgm"`` (semi-global aggregation of census costs, see the module's notes) or
            ``"none"`` (best NCC along the row).
        path_length: pixels of each of the 8 aggregation paths that end at the point.
        penalties: ``(P1, P2)``, the aggregation's penalties for a 1-px disparity change and for a
            larger one, in census bits (libSGM's defaults for a 9x7 census).
        census_blur: standard deviation (pixels) of the Gaussian that smooths the images before the
            census transform, against pixel noise; 0 for none.
        refine_slopes: with aggregation, refine the disparity's horizontal and vertical slopes across
            the window together with the shift (an affine window, for slanted surfaces).
        refine_vertical: with aggregation, also refine a vertical offset of the right window (at most
            ``max_vertical`` px), a nuisance parameter against a rectification that leaves the rows a
            fraction of a pixel apart (Middlebury's pairs: 0.1-0.3 px); the returned right pixel stays
            on the rectified row.
        max_vertical: pixels, the bound of that vertical offset.
        robust: with aggregation, the Tukey biweight cutoff of the refinement, in robust standard
            deviations of the window's residuals (iteratively reweighted: pixels that do not fit, such
            as a foreground edge that covers part of the right window, a highlight, lose their weight);
            0 for plain weighted least squares. With ``support="adaptive"`` the refinement's weights
            are also symmetric: the left window's support weights times each right-window pixel's
            colour likeness to the right window's centre.
        switch_margin: with aggregation, the minimum of each of the 8 paths that lies more than 1 px
            from the summed minimum is refined too, and replaces the match when its NCC is higher by
            more than this (at a depth edge the paths that come from the point's own surface are the
            ones that are right); ``inf`` to keep the summed minimum.
        lr_subpixel: with aggregation, pixels: the refined right window, refined back into the left
            image from the refined match (with the right window's own support weights), must land
            this close to the left pixel; ``inf`` for the integer check (``lr_tolerance``) alone.

    Raises:
        ValueError: for out-of-range arguments or a rig whose baseline is not horizontal.
    """

    def __init__(self, rig: StereoRig, window: int = 11, min_depth: float = 0.5, max_depth: float = math.inf,
                 min_texture: float = 0.008, min_score: float = 0.5, max_ambiguity: float = 0.9,
                 min_margin: float = 0.02, lr_tolerance: float = 1.0, refine_iterations: int = 5,
                 support: str = "adaptive", gamma_colour: float = 12.0, gamma_space: float | None = None,
                 slant: bool = False, symmetric: bool = False, aggregation: str = "sgm", path_length: int = 32,
                 penalties: tuple[int, int] = (10, 120), census_blur: float = 0.7, refine_slopes: bool = True,
                 refine_vertical: bool = True, max_vertical: float = 1.5, robust: float = 3.0,
                 switch_margin: float = 0.05, lr_subpixel: float = 0.75):
        if int(window) != window or window < 3 or window % 2 == 0:
            raise ValueError(f"window must be an odd integer >= 3, got {window}")
        if not (min_depth > 0) or not (max_depth > min_depth):
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth} .. {max_depth}")
        if not 0 <= max_ambiguity <= 1:
            raise ValueError(f"max_ambiguity must be in [0, 1], got {max_ambiguity}")
        if not lr_tolerance > 0:
            raise ValueError(f"lr_tolerance must be positive, got {lr_tolerance}")
        self.rig = rig
        self.window = int(window)
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)
        self.min_texture = float(min_texture)
        self.min_score = float(min_score)
        self.max_ambiguity = float(max_ambiguity)
        self.min_margin = float(min_margin)
        self.lr_tolerance = float(lr_tolerance)
        self.refine_iterations = int(refine_iterations)
        if support not in ("adaptive", "box"):
            raise ValueError(f"support must be 'adaptive' or 'box', got {support!r}")
        if not gamma_colour > 0:
            raise ValueError(f"gamma_colour must be positive, got {gamma_colour}")
        self.support = support
        if aggregation not in ("sgm", "none"):
            raise ValueError(f"aggregation must be 'sgm' or 'none', got {aggregation!r}")
        if int(path_length) != path_length or path_length < 1:
            raise ValueError(f"path_length must be a positive integer, got {path_length}")
        p1, p2 = penalties
        if not 0 <= p1 <= p2 <= 1000 or int(p1) != p1 or int(p2) != p2:
            raise ValueError(f"penalties must be integers with 0 <= P1 <= P2 <= 1000, got {penalties}")
        self.aggregation = aggregation
        self.path_length = int(path_length)
        self.penalties = (int(p1), int(p2))
        if not census_blur >= 0:
            raise ValueError(f"census_blur must be >= 0, got {census_blur}")
        self.census_blur = float(census_blur)
        self.refine_slopes = bool(refine_slopes)
        self.refine_vertical = bool(refine_vertical)
        if not max_vertical >= 0:
            raise ValueError(f"max_vertical must be >= 0, got {max_vertical}")
        self.max_vertical = float(max_vertical)
        if not robust >= 0:
            raise ValueError(f"robust must be >= 0 (0 = off), got {robust}")
        self.robust = float(robust)
        if not switch_margin >= 0:
            raise ValueError(f"switch_margin must be >= 0, got {switch_margin}")
        self.switch_margin = float(switch_margin)
        if not lr_subpixel > 0:
            raise ValueError(f"lr_subpixel must be positive, got {lr_subpixel}")
        self.lr_subpixel = float(lr_subpixel)
        self.slant = bool(slant)
        self.symmetric = bool(symmetric)
        self._shears = np.array([-0.3, -0.15, 0.0, 0.15, 0.3])
        self._top_k = 5
        self.gamma_colour = float(gamma_colour)
        self.gamma_space = float(gamma_space) if gamma_space is not None else float(self.window)
        if not self.gamma_space > 0:
            raise ValueError(f"gamma_space must be positive, got {gamma_space}")
        self._build_rectification()

    # ------------------------------------------------------------------ rectification
    def _build_rectification(self) -> None:
        rig = self.rig
        R1, R2 = cv2.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, rig.image_size, rig.R, rig.T.reshape(3, 1),
                                   flags=0)[:2]  # only the rotations are used
        t = R2 @ rig.T  # translation in the rectified right frame
        if abs(t[0]) < 10 * max(abs(t[1]), abs(t[2]), 1e-12) or abs(rig.T[0]) < abs(rig.T[1]):
            raise ValueError(f"match_points needs a side-by-side rig (baseline along x); T = {rig.T.tolist()}")
        f = float(np.mean([rig.K1[0, 0], rig.K1[1, 1], rig.K2[0, 0], rig.K2[1, 1]]))
        cxl = rig.K1[0, 2] - f * R1[0, 2] / R1[2, 2]
        cy = rig.K1[1, 2] - f * R1[1, 2] / R1[2, 2]
        cxr = rig.K2[0, 2] - f * R2[0, 2] / R2[2, 2]
        self._R1, self._R2 = R1, R2
        self._Kl = np.array([[f, 0.0, cxl], [0.0, f, cy], [0.0, 0.0, 1.0]])
        self._Kr = np.array([[f, 0.0, cxr], [0.0, f, cy], [0.0, 0.0, 1.0]])
        self._tx = float(t[0])
        self._f = f
        w, h = rig.image_size
        self._maps = []
        for K, D, Rr, Kn in ((rig.K1, rig.D1, R1, self._Kl), (rig.K2, rig.D2, R2, self._Kr)):
            identity = (np.abs(Rr - np.eye(3)).max() < 1e-12 and not np.any(D) and np.abs(Kn - K).max() < 1e-9)
            if identity:
                self._maps.append(None)
            else:
                mx, my = cv2.initUndistortRectifyMap(K, D, Rr, Kn, (w, h), cv2.CV_32FC1)
                valid = cv2.remap(np.ones((h, w), np.float32), mx, my, cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0.0) > 0.999
                self._maps.append((mx, my, valid))

    @property
    def rectified_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """The (3, 3) camera matrices of the rectified left and right image the matcher uses."""
        return self._Kl.copy(), self._Kr.copy()

    def shift_range(self) -> tuple[float, float]:
        """Range of ``u_right - u_left`` in the rectified images for the depth range, pixels."""
        offset = self._Kr[0, 2] - self._Kl[0, 2]
        a = self._f * self._tx / self.min_depth + offset
        b = (self._f * self._tx / self.max_depth if math.isfinite(self.max_depth) else 0.0) + offset
        return min(a, b), max(a, b)

    def _rectify(self, image: np.ndarray, which: int) -> tuple[np.ndarray, np.ndarray | None]:
        m = self._maps[which]
        if m is None:
            return image, None
        mx, my, valid = m
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT), valid

    # ------------------------------------------------------------------ matching
    def match(self, left: np.ndarray, right: np.ndarray, left_uv: object) -> tuple[np.ndarray, np.ndarray]:
        """Match left pixels into the right image.

        Args:
            left, right: the original (unrectified) images, (H, W) grey or (H, W, 3) BGR, uint8 or
                uint16 (or float in [0, 1]), of the rig's size.
            left_uv: (N, 2) pixels ``[u, v]`` in the left image.

        Returns:
            ``(right_uv, score)``: (N, 2) float64 right pixels (NaN where refused) and (N,) float64
            correlation in [-1, 1] (NaN where refused).
        """
        res = self.match_detailed(left, right, left_uv)
        return res.right_uv, res.score

    def match_detailed(self, left: np.ndarray, right: np.ndarray, left_uv: object) -> MatchResult:
        """As :meth:`match`, with the refusal reason, rectified disparity and second peak."""
        uv = _as_points(left_uv, "left_uv")
        colour = _is_colour(left) and _is_colour(right)
        w, h = self.rig.image_size
        images = []
        for name, img in (("left", left), ("right", right)):
            c, full = _to_float(img, f"{name} image", colour)
            if c.shape[:2] != (h, w):
                raise ValueError(f"{name} image is {c.shape[1]}x{c.shape[0]}, the rig is for {w}x{h}")
            images.append((c, full))
        full = max(images[0][1], images[1][1])
        scale = np.float32(255.0 / full)  # everything in 8-bit grey levels from here on
        Lc, valid_l = self._rectify(images[0][0] * scale, 0)
        Rc, valid_r = self._rectify(images[1][0] * scale, 1)
        Lr = cv2.cvtColor(Lc, cv2.COLOR_BGR2GRAY) if colour else Lc
        Rr = cv2.cvtColor(Rc, cv2.COLOR_BGR2GRAY) if colour else Rc
        opts = _SearchOptions(r=self.window // 2, adaptive=self.support == "adaptive",
                              gamma_colour=self.gamma_colour, gamma_space=self.gamma_space)
        n = uv.shape[0]
        reason = np.zeros(n, np.uint8)
        finite = np.all(np.isfinite(uv), axis=1)
        reason[~finite] = Refusal.NOT_FINITE
        xy = undistort_points(uv, self.rig.K1, self.rig.D1, R=self._R1, P=self._Kl)  # rectified left (N, 2)
        s_lo, s_hi = self.shift_range()
        s0, s1 = math.floor(s_lo), math.ceil(s_hi)
        r = self.window // 2

        if self.aggregation == "sgm":
            shift, score, second, ambiguity, agreement = self._match_sgm(Lr, Rr, Lc, Rc, valid_l, valid_r, xy, s0,
                                                                         s1, opts, reason)
            return self._result(xy, shift, score, reason, second, ambiguity, agreement)

        # ---- forward search: left window against every right window of the row
        fwd = _search(Lr, Rr, Lc, valid_l, valid_r, xy, s0, s1, opts, reason, self.min_texture * 255.0)
        best, second, k, k_first, scores, weights = fwd
        cand = reason == Refusal.OK
        shift = np.full(n, np.nan)
        shear = np.zeros(n)
        rescore = self.slant or (self.symmetric and opts.adaptive)
        if rescore and cand.any():
            idx = np.flatnonzero(cand)
            s_int, g, b2, sec2 = _rescore(Lr, Rr, xy[idx], scores[idx], k_first[idx], weights[idx], r,
                                          self._shears if self.slant else np.zeros(1), self._top_k,
                                          Rc if self.symmetric and opts.adaptive else None, self.gamma_colour)
            shift[idx], shear[idx], best[idx], second[idx] = s_int, g, b2, sec2
        else:
            shift[cand] = k_first[cand] + k[cand] + _parabola(scores, k, cand)
        score = best.copy()
        low = cand & ~(best >= self.min_score)
        reason[low] = Refusal.LOW_SCORE
        with np.errstate(divide="ignore", invalid="ignore"):
            amb = np.where(np.isfinite(second), (1.0 - best) / np.maximum(1.0 - second, 1e-12), 0.0)
        margin = np.where(np.isfinite(second), best - second, np.inf)
        ambiguous = (reason == Refusal.OK) & ((amb > self.max_ambiguity) | (margin < self.min_margin))
        ambiguity = np.where(cand, amb, np.nan)
        reason[ambiguous] = Refusal.AMBIGUOUS

        # ---- sub-pixel: Gauss-Newton on the zero-mean NCC objective
        ok = reason == Refusal.OK
        if self.refine_iterations and ok.any():
            refined, ncc, conv = _refine(Lr, Rr, xy[ok], shift[ok], weights[ok], r, self.refine_iterations,
                                         shear[ok])
            idx = np.flatnonzero(ok)
            bad = ~conv
            shift[idx[~bad]] = refined[~bad]
            score[idx[~bad]] = ncc[~bad]
            reason[idx[bad]] = Refusal.REFINEMENT

        # ---- left-right check: the right window, matched back along the left row
        ok = reason == Refusal.OK
        if ok.any():
            xr = xy[ok].copy()
            xr[:, 0] += shift[ok]
            sub_reason = np.zeros(int(ok.sum()), np.uint8)
            b_best, _, b_k, b_first, b_scores, b_w = _search(Rr, Lr, Rc, valid_r, valid_l, xr, -s1, -s0, opts,
                                                             sub_reason, -1.0)
            back = np.full(xr.shape[0], np.nan)
            good = sub_reason == Refusal.OK
            if rescore and good.any():
                gi = np.flatnonzero(good)
                back[gi] = _rescore(Rr, Lr, xr[gi], b_scores[gi], b_first[gi], b_w[gi], r,
                                    self._shears if self.slant else np.zeros(1), self._top_k,
                                    Lc if self.symmetric and opts.adaptive else None, self.gamma_colour)[0]
                tol = self.lr_tolerance + 0.5  # the back match is integer here
            else:
                back[good] = b_first[good] + b_k[good] + _parabola(b_scores, b_k, good)
                tol = self.lr_tolerance
            # back is the shift from the right position to the left one: should be -shift
            err = np.abs(back + shift[ok])
            fail = ~(err <= tol)
            idx = np.flatnonzero(ok)
            reason[idx[fail]] = Refusal.LEFT_RIGHT

        return self._result(xy, shift, score, reason, second, ambiguity)

    def _result(self, xy: np.ndarray, shift: np.ndarray, score: np.ndarray, reason: np.ndarray,
                second: np.ndarray, ambiguity: np.ndarray, agreement: np.ndarray | None = None) -> MatchResult:
        n = xy.shape[0]
        ok = reason == Refusal.OK
        right_uv = np.full((n, 2), np.nan)
        if ok.any():
            rect_right = xy[ok].copy()
            rect_right[:, 0] += shift[ok]
            right_uv[ok] = self._unrectify_right(rect_right)
        disparity = np.where(ok, -shift, np.nan)
        return MatchResult(right_uv=right_uv, score=np.where(ok, np.clip(score, -1.0, 1.0), np.nan),
                           reason=reason, disparity=disparity, second=second, ambiguity=ambiguity,
                           path_agreement=agreement)

    def _match_sgm(self, Lr: np.ndarray, Rr: np.ndarray, Lc: np.ndarray, Rc: np.ndarray,
                   valid_l: np.ndarray | None, valid_r: np.ndarray | None, xy: np.ndarray, s0: int, s1: int,
                   opts: _SearchOptions, reason: np.ndarray):
        """Shift, NCC score, second-candidate NCC, ambiguity ratio and path agreement (all (N,)) by
        semi-global aggregation; sets ``reason``."""
        n = xy.shape[0]
        r = opts.r
        size = 2 * r + 1
        h, w = Lr.shape
        shift = np.full(n, np.nan)
        score = np.full(n, np.nan)
        second = np.full(n, np.nan)
        ambiguity = np.full(n, np.nan)
        agreement = np.full(n, np.nan)
        s0, s1 = max(s0, 2 * r - (w - 1)), min(s1, (w - 1) - 2 * r)  # shifts that can keep a window inside
        if s1 - s0 < 2:
            reason[reason == Refusal.OK] = Refusal.OFF_IMAGE
            return shift, score, second, ambiguity, agreement
        lo, hi, weights = _prepare_templates(Lr, Lc, valid_l, xy, s0, s1, opts, reason, self.min_texture * 255.0)
        idx = np.flatnonzero(reason == Refusal.OK)
        if not idx.size:
            return shift, score, second, ambiguity, agreement
        cx = np.rint(xy[idx, 0]).astype(np.int64)
        cy = np.rint(xy[idx, 1]).astype(np.int64)
        # census codes on the rows that the points' paths cross
        k = self.path_length
        need = np.zeros(h + 2 * k, bool)
        for d in range(-(k - 1), k):
            need[cy + d + k] = True
        rows = np.flatnonzero(need[k:k + h])
        hw, hh = _CENSUS_HALF
        bits = (2 * hw + 1) * (2 * hh + 1) - 1
        sig = self.census_blur
        code_l, code_r = (_census(cv2.GaussianBlur(img, (0, 0), sig) if sig > 0 else img, rows, hw, hh)
                          for img in (Lr, Rr))
        census_ok, window_ok = [], []
        for valid in (valid_l, valid_r):
            if valid is None:
                census_ok.append(None)
                window_ok.append(None)
            else:
                v8 = valid.astype(np.uint8)
                census_ok.append(cv2.erode(v8, np.ones((2 * hh + 1, 2 * hw + 1), np.uint8)).astype(bool))
                window_ok.append(cv2.erode(v8, np.ones((size + 1, size + 1), np.uint8)).astype(bool))
        p1, p2 = self.penalties
        span = s1 - s0 + 1
        shifts = s0 + np.arange(span)

        # ---- forward: aggregated cost of every shift at the left point, and each path's own minimum
        S, paths = _sgm_point_costs(code_l, code_r, census_ok[1], cx, cy, s0, s1, k, p1, p2, bits,
                                    with_paths=True)
        valid = (shifts[None, :] >= lo[idx, None]) & (shifts[None, :] <= hi[idx, None])
        if window_ok[1] is not None:
            valid &= window_ok[1][cy[:, None], np.clip(cx[:, None] + shifts[None, :], 0, w - 1)]
        kk, off, best, sec, sec_k = _cost_minima(S, valid)
        path_k = np.argmin(np.where(valid[:, None, :], paths, np.iinfo(paths.dtype).max), axis=2)  # (M, 8)
        dead = ~np.isfinite(best)
        reason[idx[dead]] = Refusal.OFF_IMAGE
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(np.isfinite(sec), best / np.maximum(sec, 1e-12), 0.0)
        reason[idx[~dead & (ratio > self.max_ambiguity)]] = Refusal.AMBIGUOUS
        ambiguity[idx] = np.where(dead, np.nan, ratio)
        agreement[idx] = np.where(dead, np.nan, (np.abs(path_k - kk[:, None]) <= 1).sum(axis=1))
        has_sec = ~dead & np.isfinite(sec)
        if has_sec.any():  # the NCC of the second candidate, for MatchResult.second
            j = idx[has_sec]
            offs = np.arange(-r, r + 1, dtype=np.float64)
            dx, dy = (a.reshape(1, -1) for a in np.meshgrid(offs, offs))
            px, py = xy[j, 0, None] + dx, xy[j, 1, None] + dy
            second[j] = _weighted_ncc(_bilinear(Lr, px, py), _bilinear(Rr, px + (s0 + sec_k[has_sec])[:, None], py),
                                      weights[j].astype(np.float64))
        shift[idx] = s0 + kk + off
        keep = reason[idx] == Refusal.OK
        idx, path_k, kk = idx[keep], path_k[keep], kk[keep]

        # ---- sub-pixel: robust Gauss-Newton on the weighted zero-mean NCC, from the aggregated cost's
        # parabola, from +-1 px beside it, and from each path's own minimum where it lies elsewhere
        if idx.size:
            guide_r = Rc if opts.adaptive else None
            refine = dict(iterations=self.refine_iterations, gamma_colour=self.gamma_colour,
                          slopes=self.refine_slopes, vertical=self.refine_vertical, robust=self.robust,
                          max_vertical=self.max_vertical)
            m = idx.size
            owner, start = [np.arange(m)], [shift[idx]]
            if self.refine_iterations:
                owner += [np.arange(m), np.arange(m)]
                start += [shift[idx] - 1.0, shift[idx] + 1.0]
                if np.isfinite(self.switch_margin):
                    tried = np.empty((m, 0), np.int64)
                    for q in range(path_k.shape[1]):  # paths whose minimum is elsewhere (and not yet tried)
                        alt = (np.abs(path_k[:, q] - kk) > 1) & np.all(np.abs(tried - path_k[:, q:q + 1]) > 1, axis=1)
                        tried = np.concatenate([tried, np.where(alt, path_k[:, q], -10**6)[:, None]], axis=1)
                        owner.append(np.flatnonzero(alt))
                        start.append((s0 + path_k[alt, q]).astype(np.float64))
            owner, start = np.concatenate(owner), np.concatenate(start)
            s_, n_, c_ = _refine_robust(Lr, Rr, guide_r, xy[idx[owner]], start, weights[idx[owner]], r, **refine)
            fixed, ncc, conv = s_[:m].copy(), n_[:m].copy(), c_[:m].copy()
            for lo_, hi_ in ((m, 2 * m), (2 * m, 3 * m)) if self.refine_iterations else ():
                # +-1 px: the better converged optimum of the same neighbourhood
                better = c_[lo_:hi_] & (~conv | (n_[lo_:hi_] > ncc))
                fixed[better], ncc[better], conv[better] = s_[lo_:hi_][better], n_[lo_:hi_][better], True
            if owner.size > 3 * m:  # the paths' own minima: kept when clearly better
                j, sa, na, ca = owner[3 * m:], s_[3 * m:], n_[3 * m:], c_[3 * m:]
                best_alt = np.full(m, -np.inf)
                np.maximum.at(best_alt, j[ca], na[ca])
                pick = ca & (na == best_alt[j]) & (na > ncc[j] + self.switch_margin)
                jb = j[pick]
                fixed[jb], ncc[jb], conv[jb] = sa[pick], na[pick], True
            shift[idx[conv]] = fixed[conv]
            score[idx] = ncc
            reason[idx[~conv]] = Refusal.REFINEMENT
            idx = idx[conv]

        # ---- left-right: the right pixel's aggregated cost over the whole range, back along the left row
        if idx.size:
            s_int = np.rint(shift[idx]).astype(np.int64)
            cxi, cyi = np.rint(xy[idx, 0]).astype(np.int64), np.rint(xy[idx, 1]).astype(np.int64)
            xr = cxi + s_int
            S_back = _sgm_point_costs(code_r, code_l, census_ok[0], xr, cyi, -s1, -s0, k, p1, p2, bits)
            back = -s1 + np.arange(span)
            vb = (xr[:, None] + back[None, :] >= r) & (xr[:, None] + back[None, :] <= w - 1 - r)
            if window_ok[0] is not None:
                vb &= window_ok[0][cyi[:, None], np.clip(xr[:, None] + back[None, :], 0, w - 1)]
            kb = _cost_minima(S_back, vb)[0]
            fail = np.abs(back[kb] + s_int) > self.lr_tolerance
            reason[idx[fail]] = Refusal.LEFT_RIGHT
            idx = idx[~fail]
        # ... and at sub-pixel precision: the refined right window refined back into the left image
        if idx.size and self.refine_iterations and np.isfinite(self.lr_subpixel):
            xr = xy[idx].copy()
            xr[:, 0] += shift[idx]
            sub = np.zeros(idx.size, np.uint8)  # the right windows' own support weights (no texture test)
            weights_r = _prepare_templates(Rr, Rc, None, xr, -s1, -s0, opts, sub, -1.0)[2]
            back, _, conv = _refine_robust(Rr, Lr, Lc if opts.adaptive else None, xr, -shift[idx], weights_r, r,
                                           **refine)
            fail = (sub != Refusal.OK) | ~conv | ~(np.abs(back + shift[idx]) <= self.lr_subpixel)
            reason[idx[fail]] = Refusal.LEFT_RIGHT
            idx = idx[~fail]

        if idx.size:
            low = ~(score[idx] >= self.min_score)
            reason[idx[low]] = Refusal.LOW_SCORE
            # a repeated pattern: the aggregated costs of its copies differ by noise alone, the NCC says so
            close = ~low & (score[idx] - second[idx] < self.min_margin)
            reason[idx[close]] = Refusal.AMBIGUOUS
        return shift, score, second, ambiguity, agreement

    def _unrectify_right(self, rect: np.ndarray) -> np.ndarray:
        """Rectified right pixels (N, 2) -> original (distorted) right pixels (N, 2)."""
        if self._maps[1] is None:
            return rect.copy()
        rays = np.concatenate([rect, np.ones((rect.shape[0], 1))], axis=1) @ np.linalg.inv(self._Kr).T
        rays = rays @ self._R2  # R2^T ray: into the original right camera frame
        uv = cv2.projectPoints(np.ascontiguousarray(rays), np.zeros(3), np.zeros(3), self.rig.K2, self.rig.D2)[0]
        return uv.reshape(-1, 2)


def match_points(left_gray: np.ndarray, right_gray: np.ndarray, left_uv: object, rig: StereoRig,
                 **options: object) -> tuple[np.ndarray, np.ndarray]:
    """Match left pixels into the right image along their epipolar lines (NCC, sub-pixel).

    Args:
        left_gray, right_gray: original images of the rig's size, (H, W) grey or (H, W, 3) BGR,
            uint8 or uint16.
        left_uv: (N, 2) pixels ``[u, v]`` in the left image.
        rig: the calibrated rig.
        **options: the keyword arguments of :class:`StereoMatcher` (``window``, ``min_depth``,
            ``max_depth``, ``min_texture``, ``min_score``, ``max_ambiguity``, ``min_margin``, ``lr_tolerance``,
            ``refine_iterations``, ``support``, ``aggregation``, ``path_length``, ``penalties``,
            ``census_blur``, ``refine_slopes``, ``refine_vertical``, ``robust``, ``switch_margin``,
            ``lr_subpixel``, ...).

    Returns:
        ``(right_uv, score)``: (N, 2) float64 pixels in the original right image and (N,) float64
        NCC in [-1, 1]; both NaN for a point without a trustworthy match.

    For many pairs from one rig, build a :class:`StereoMatcher` once (it holds the rectification).
    """
    return StereoMatcher(rig, **options).match(left_gray, right_gray, left_uv)


# ---------------------------------------------------------------------- internals
@dataclass(frozen=True)
class _SearchOptions:
    r: int  # half window
    adaptive: bool
    gamma_colour: float
    gamma_space: float


def _support_weights(guide: np.ndarray, opts: _SearchOptions, spatial: np.ndarray) -> np.ndarray:
    """(S, S) float32 weights summing to 1 from a guide window (S, S) or (S, S, C), 8-bit levels."""
    if not opts.adaptive:
        return np.full(spatial.shape, 1.0 / spatial.size, np.float32)
    centre = guide[opts.r, opts.r]
    diff = np.abs(guide - centre)
    if diff.ndim == 3:
        diff = diff.mean(axis=2)
    w = spatial * np.exp(-diff / np.float32(opts.gamma_colour))
    return (w / w.sum()).astype(np.float32)


def _search(src: np.ndarray, dst: np.ndarray, guide: np.ndarray, valid_src: np.ndarray | None,
            valid_dst: np.ndarray | None, xy: np.ndarray, s0: int, s1: int, opts: _SearchOptions,
            reason: np.ndarray, min_std: float):
    """Weighted zero-mean NCC of the window of ``src`` at each ``xy`` against ``dst`` at ``xy + (s, 0)``.

    ``src``/``dst`` are (H, W) float32 grey in 8-bit levels, ``guide`` the (H, W[, 3]) image the
    support weights of the ``src`` window come from. Shifts ``s`` are integers in ``[s0, s1]``
    clipped per point to the image. Sets ``reason`` in place (OFF_IMAGE, FLAT) for points still OK.
    With weights ``w`` (sum 1) on the template ``T`` and a right window ``I``:
    ``ncc = sum w (T - mu_T)(I - mu_I) / sqrt(var_w(T) var_w(I))``, three ``cv2.matchTemplate``
    (TM_CCORR) passes per point.

    Returns:
        best (N,), second (N,) NCC of the best and second local peak; k (N,) int index of the best
        in each row of ``scores``; first (N,) int shift of column 0; scores (N, L) float32 padded
        with -inf; weights (N, S*S) float32 support weights of each template.
    """
    r = opts.r
    h, w = src.shape[:2]
    n = xy.shape[0]
    size = 2 * r + 1
    best = np.full(n, np.nan)
    second = np.full(n, np.nan)
    k = np.zeros(n, np.int64)
    first = np.zeros(n, np.int64)
    weights = np.zeros((n, size * size), np.float32)
    offs = np.arange(-r, r + 1, dtype=np.float32)
    spatial = np.exp(-np.hypot(offs[None, :], offs[:, None]) / np.float32(opts.gamma_space)).astype(np.float32)
    todo = np.flatnonzero(reason == Refusal.OK)
    x, y = xy[:, 0], xy[:, 1]
    inside = np.zeros(n, bool)
    with np.errstate(invalid="ignore"):
        inside[todo] = ((np.floor(x[todo] - r) >= 0) & (np.ceil(x[todo] + r) <= w - 1)
                        & (np.floor(y[todo] - r) >= 0) & (np.ceil(y[todo] + r) <= h - 1))
    lo = np.zeros(n, np.int64)
    hi = np.zeros(n, np.int64)
    lo[inside] = np.maximum(s0, np.ceil(r - x[inside]).astype(np.int64))
    hi[inside] = np.minimum(s1, np.floor(w - 1 - r - x[inside]).astype(np.int64))
    inside &= hi - lo >= 2
    reason[(reason == Refusal.OK) & ~inside] = Refusal.OFF_IMAGE
    todo = np.flatnonzero(inside)
    length = int((hi - lo + 1)[todo].max()) if todo.size else 1
    scores = np.full((n, length), -np.inf, np.float32)
    ccorr = cv2.TM_CCORR
    for i in todo:
        xi, yi = float(x[i]), float(y[i])
        if valid_src is not None:
            iy, ix = int(math.floor(yi)) - r, int(math.floor(xi)) - r
            if not valid_src[iy:iy + size + 1, ix:ix + size + 1].all():
                reason[i] = Refusal.OFF_IMAGE
                continue
        tpl = cv2.getRectSubPix(src, (size, size), (xi, yi))
        if float(tpl.std()) < min_std:
            reason[i] = Refusal.FLAT
            continue
        wt = _support_weights(tpl if guide is src else cv2.getRectSubPix(guide, (size, size), (xi, yi)),
                              opts, spatial)
        mu_t = float((wt * tpl).sum())
        tz = tpl - np.float32(mu_t)
        var_t = float((wt * tz * tz).sum())
        a, b = int(lo[i]), int(hi[i])
        strip = cv2.getRectSubPix(dst, (b - a + size, size), (xi + 0.5 * (a + b), yi)) - np.float32(mu_t)
        m1 = cv2.matchTemplate(strip, wt, ccorr).reshape(-1)  # sum w I
        m2 = cv2.matchTemplate(strip * strip, wt, ccorr).reshape(-1)  # sum w I^2
        cov = cv2.matchTemplate(strip, wt * tz, ccorr).reshape(-1)  # sum w (T - mu_T) I
        var_i = np.maximum(m2 - m1 * m1, 1e-6)
        res = np.clip(cov / np.sqrt(var_t * var_i), -1.0, 1.0)
        if valid_dst is not None:
            iy, ix = int(math.floor(yi)) - r, int(math.floor(xi)) + a - r
            band = valid_dst[iy:iy + size + 1, ix:ix + b - a + size + 1].all(axis=0)
            bad = np.convolve(~band, np.ones(size + 1), "valid")[: res.size] > 0
            res[bad] = -np.inf
        scores[i, : res.size] = res
        first[i] = a
        weights[i] = wt.reshape(-1)
    todo = todo[reason[todo] == Refusal.OK]
    if todo.size:
        sc = scores[todo]
        kk = np.argmax(sc, axis=1)
        bb = sc[np.arange(todo.size), kk].astype(np.float64)
        # second peak: the best local maximum more than 2 shifts away from the best
        left_n = np.concatenate([np.full((todo.size, 1), -np.inf, np.float32), sc[:, :-1]], axis=1)
        right_n = np.concatenate([sc[:, 1:], np.full((todo.size, 1), -np.inf, np.float32)], axis=1)
        peaks = (sc > left_n) & (sc >= right_n) & np.isfinite(sc)
        cols = np.arange(sc.shape[1])[None, :]
        peaks &= np.abs(cols - kk[:, None]) > 2
        sec = np.where(peaks, sc, -np.inf).max(axis=1).astype(np.float64)
        sec[~np.isfinite(sec)] = np.nan
        best[todo], second[todo], k[todo] = bb, sec, kk
        dead = ~np.isfinite(bb)
        reason[todo[dead]] = Refusal.OFF_IMAGE
    return best, second, k, first, scores, weights


def _weighted_ncc(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise weighted zero-mean NCC of (M, P) windows with (M, P) weights summing to 1."""
    az = a - np.sum(a * w, axis=1, keepdims=True)
    bz = b - np.sum(b * w, axis=1, keepdims=True)
    num = np.sum(w * az * bz, axis=1)
    den = np.sqrt(np.sum(w * az * az, axis=1) * np.sum(w * bz * bz, axis=1)) + 1e-12
    return num / den


def _rescore(src: np.ndarray, dst: np.ndarray, xy: np.ndarray, scores: np.ndarray, first: np.ndarray,
             weights: np.ndarray, r: int, shears: np.ndarray, top_k: int, dst_guide: np.ndarray | None = None,
             gamma_colour: float = 12.0):
    """Re-score the ``top_k`` best peaks of each row of ``scores``.

    For each candidate integer shift ``c`` (a local maximum of the row), the weighted NCC is
    evaluated at ``c + o`` (``o`` in -1, 0, 1) with the right window's rows shifted by
    ``g * dy`` for each shear ``g`` (``dy`` the row offset in the window): a surface whose
    disparity changes along the image's columns is matched by a sheared window. With
    ``dst_guide`` the weights become symmetric: the left window's weights times the colour
    likeness of each right-window pixel to the right window's centre (Yoon & Kweon's form).

    Returns:
        shift (M,) float: the best integer shift; shear (M,): its shear; best (M,): its NCC;
        second (M,): the best NCC of the candidates more than 2 shifts away (NaN if none).
    """
    m = xy.shape[0]
    sc = scores
    left_n = np.concatenate([np.full((m, 1), -np.inf, np.float32), sc[:, :-1]], axis=1)
    right_n = np.concatenate([sc[:, 1:], np.full((m, 1), -np.inf, np.float32)], axis=1)
    peaks = np.where((sc > left_n) & (sc >= right_n) & np.isfinite(sc), sc, -np.inf)
    kk = min(top_k, sc.shape[1])
    order = np.argsort(-peaks, axis=1)[:, :kk]  # (M, K)
    valid = np.isfinite(np.take_along_axis(peaks, order, axis=1))
    cand = first[:, None] + order  # (M, K) integer shifts
    offs = np.arange(-r, r + 1, dtype=np.float64)
    dx, dy = (a.reshape(1, -1) for a in np.meshgrid(offs, offs))  # (1, P)
    px = xy[:, 0, None] + dx
    py = xy[:, 1, None] + dy
    tpl = _bilinear(src, px, py)  # (M, P)
    wl = weights.astype(np.float64)
    centre = (2 * r + 1) * r + r
    steps = np.array([-1.0, 0.0, 1.0])
    ncc = np.full((m, kk, steps.size, shears.size), -np.inf)
    for a in range(kk):
        for b, o in enumerate(steps):
            for c, g in enumerate(shears):
                qx = px + (cand[:, a, None] + o) + g * dy
                w = wl
                if dst_guide is not None:
                    gw = _bilinear(dst_guide, qx, py)  # (M, P[, C])
                    diff = np.abs(gw - gw[:, centre:centre + 1])
                    if diff.ndim == 3:
                        diff = diff.mean(axis=2)
                    w = wl * np.exp(-diff / gamma_colour)
                    w = w / np.sum(w, axis=1, keepdims=True)
                ncc[:, a, b, c] = _weighted_ncc(tpl, _bilinear(dst, qx, py), w)
    # positions that leave the image are clamped by _bilinear; the first search already kept the
    # candidates' windows inside, the +-1 steps and shears move them by at most 1 + 0.3 r pixels
    ncc[~valid] = -np.inf
    flat = ncc.reshape(m, -1)
    best_i = np.argmax(flat, axis=1)
    a_i, b_i, c_i = np.unravel_index(best_i, ncc.shape[1:])
    rows = np.arange(m)
    best = flat[rows, best_i]
    shift = cand[rows, a_i] + steps[b_i]
    per_cand = ncc.max(axis=(2, 3))  # (M, K)
    far = np.abs(cand - shift[:, None]) > 2
    second = np.where(far & valid, per_cand, -np.inf).max(axis=1)
    second[~np.isfinite(second)] = np.nan
    best[~np.isfinite(best)] = np.nan
    return shift.astype(np.float64), shears[c_i], best, second


def _parabola(scores: np.ndarray, k: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Sub-pixel offset in [-0.5, 0.5] of the peak at ``k`` from a parabola through its neighbours."""
    idx = np.flatnonzero(mask)
    kk = k[idx]
    length = scores.shape[1]
    c0 = scores[idx, kk].astype(np.float64)
    cm = np.where(kk > 0, scores[idx, np.maximum(kk - 1, 0)], -np.inf).astype(np.float64)
    cp = np.where(kk < length - 1, scores[idx, np.minimum(kk + 1, length - 1)], -np.inf).astype(np.float64)
    denom = cm - 2.0 * c0 + cp
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(np.isfinite(denom) & (denom < 0), 0.5 * (cm - cp) / denom, 0.0)
    return np.clip(off, -0.5, 0.5)


def _refine(L: np.ndarray, R: np.ndarray, xy: np.ndarray, shift: np.ndarray, weights: np.ndarray, r: int,
            iterations: int, shear: np.ndarray | None = None):
    """Gauss-Newton on the horizontal shift maximising zero-mean NCC, all points at once.

    The left window is fixed; the right window is resampled (bilinear) at ``x + shift``. With both
    windows normalised to zero weighted mean and unit weighted norm (``weights`` (M, P), the
    support weights of the search), minimising their squared difference is maximising the weighted
    NCC; the step uses the right window's horizontal gradient.

    Returns:
        refined shift (M,), NCC at it (M,), converged (M,) bool (stayed within 1 px of the start).
    """
    m = xy.shape[0]
    offs = np.arange(-r, r + 1, dtype=np.float64)
    dx, dy = np.meshgrid(offs, offs)  # (S, S)
    px = xy[:, 0, None] + dx.reshape(1, -1)  # (M, P)
    py = xy[:, 1, None] + dy.reshape(1, -1)
    tilt = 0.0 if shear is None else shear[:, None] * dy.reshape(1, -1)  # row-dependent shift, (M, P)
    sw = np.sqrt(weights.astype(np.float64))  # (M, P)
    tpl = _zero_mean(_bilinear(L, px, py), weights) * sw  # (M, P)
    tpl /= np.linalg.norm(tpl, axis=1, keepdims=True) + 1e-12
    s = shift.copy()
    start = shift.copy()
    for _ in range(iterations):
        qx = px + s[:, None] + tilt
        value, grad = _bilinear(R, qx, py, with_dx=True)
        zc = _zero_mean(value, weights) * sw
        g = _zero_mean(grad, weights) * sw  # d window / d shift
        nrm = np.linalg.norm(zc, axis=1, keepdims=True) + 1e-12
        # d(zc / |zc|)/ds = g/|zc| - zc (zc . g)/|zc|^3
        zn = zc / nrm
        dz = g / nrm - zn * np.sum(zn * g, axis=1, keepdims=True) / nrm
        resid = zn - tpl
        step = -np.sum(dz * resid, axis=1) / (np.sum(dz * dz, axis=1) + 1e-18)
        s = s + np.clip(step, -0.5, 0.5)
    zc = _zero_mean(_bilinear(R, px + s[:, None] + tilt, py), weights) * sw
    ncc = np.sum(zc * tpl, axis=1) / (np.linalg.norm(zc, axis=1) + 1e-12)
    conv = np.isfinite(s) & (np.abs(s - start) <= 1.0)
    return s, ncc, conv


def _zero_mean(a: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(M, P) grey windows minus their weighted mean (``weights`` (M, P), rows summing to 1)."""
    return a - np.sum(a * weights, axis=1, keepdims=True)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, with_dx: bool = False, with_dy: bool = False):
    """Bilinear samples of ``img`` (H, W) or (H, W, C) at float coordinates of any shape (edges clamped).

    Returns an array of the coordinates' shape, with a trailing C axis for a multi-channel image;
    with ``with_dx`` also the derivative of the interpolant along x, with ``with_dy`` (and
    ``with_dx``) the derivatives along x and y.
    """
    h, w = img.shape[:2]
    x = np.clip(x, 0.0, w - 1.000001)
    y = np.clip(y, 0.0, h - 1.000001)
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    at = y0.astype(np.int64) * w + x0.astype(np.int64)  # flat index of the top-left neighbour
    flat = img.reshape(h * w, -1) if img.ndim == 3 else img.reshape(-1)
    if img.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    i00 = flat[at]
    i01 = flat[at + 1]
    i10 = flat[at + w]
    i11 = flat[at + w + 1]
    value = (i00 * (1 - fx) + i01 * fx) * (1 - fy) + (i10 * (1 - fx) + i11 * fx) * fy
    if with_dx:
        ddx = (i01 - i00) * (1 - fy) + (i11 - i10) * fy
        if with_dy:
            return value, ddx, (i10 - i00) * (1 - fx) + (i11 - i01) * fx
        return value, ddx
    return value


# ---------------------------------------------------------------------- semi-global aggregation
#: the 8 path directions of semi-global matching (Hirschmüller 2008), (dx, dy) steps *towards* the point
_SGM_DIRECTIONS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, -1], [1, -1], [-1, 1]], np.int64)


def _census(img: np.ndarray, rows: np.ndarray, half_w: int, half_h: int) -> np.ndarray:
    """(H, W) uint64 census codes (Zabih & Woodfill 1994) of ``img`` on the given rows (0 elsewhere).

    Bit ``i`` is set where the ``i``-th neighbour of the ``(2 half_w + 1) x (2 half_h + 1)`` window
    (centre excluded, row-major) is darker than the centre; borders are replicated.
    """
    h, w = img.shape
    if img.dtype == np.float32 and img.size and float(img.max()) < 2047.0 and float(img.min()) >= 0.0:
        img = np.rint(img * 16.0).astype(np.int16)  # 1/16 grey level is below any noise; half the memory
    pad = cv2.copyMakeBorder(img, half_h, half_h, half_w, half_w, cv2.BORDER_REPLICATE)
    bits = (2 * half_w + 1) * (2 * half_h + 1) - 1
    if bits > 64:
        raise ValueError(f"a census window of {bits} neighbours does not fit 64 bits")
    centre = np.ascontiguousarray(pad[rows + half_h, half_w:half_w + w])
    planes = np.zeros((8, rows.size, w), np.uint8)  # byte j of the code holds bits 8j .. 8j + 7
    bit = 0
    for dy in range(-half_h, half_h + 1):
        band = pad[rows + half_h + dy]
        for dx in range(-half_w, half_w + 1):
            if dx == 0 and dy == 0:
                continue
            darker = cv2.compare(band[:, half_w + dx:half_w + dx + w], centre, cv2.CMP_LT)  # 255 or 0
            byte, b = divmod(bit, 8)
            cv2.bitwise_or(planes[byte], cv2.bitwise_and(darker, 1 << b), dst=planes[byte])
            bit += 1
    out = np.zeros((h, w), np.uint64)
    out[rows] = np.ascontiguousarray(planes.transpose(1, 2, 0)).view("<u8")[..., 0]
    return out


def _sgm_point_costs(code_src: np.ndarray, code_dst: np.ndarray, valid_dst: np.ndarray | None, cx: np.ndarray,
                     cy: np.ndarray, s0: int, s1: int, path_len: int, p1: int, p2: int, bits: int,
                     batch: int = 48, with_paths: bool = False):
    """Semi-global aggregated census cost at integer pixels ``(cx, cy)`` of ``src``, for shifts ``s0..s1``.

    The pixel's cost for shift ``s`` is the Hamming distance between its census code and that of
    ``dst`` at ``(x + s, y)``. The aggregated cost is Hirschmüller's (2008) sum over 8 directions of
    ``L_r(p, s) = C(p, s) + min(L_r(p - r, s), L_r(p - r, s +- 1) + P1, min_t L_r(p - r, t) + P2)
    - min_t L_r(p - r, t)``. For one pixel, ``L_r`` depends only on the costs along the straight path
    ``p, p - r, p - 2r, ...``, so each point needs ``8 x path_len`` cost rows, not a dense volume;
    the paths start ``path_len - 1`` steps away (they are cut at the image edge). Right pixels off the
    image or outside ``valid_dst`` cost half the ``bits`` of the census (no evidence either way).

    Returns:
        (N, s1 - s0 + 1) int32 aggregated costs, column ``j`` for shift ``s0 + j``; with ``with_paths``
        also (N, 8, s1 - s0 + 1) int16, each direction's ``L_r`` at the pixel.
    """
    h, w = code_src.shape
    n = cx.size
    span = s1 - s0 + 1
    neutral = np.uint8(bits // 2)
    # dst codes padded so that every x + s is an index, as windows of ``span`` shifts
    pad_l, pad_r = max(0, -s0), max(0, s1)
    dstp = np.zeros((h, pad_l + w + pad_r), np.uint64)
    dstp[:, pad_l:pad_l + w] = code_dst
    okp = np.zeros((h, pad_l + w + pad_r), bool)
    okp[:, pad_l:pad_l + w] = True if valid_dst is None else valid_dst
    dst_win = np.lib.stride_tricks.sliding_window_view(dstp, span, axis=1)  # (H, W', span)
    ok_win = np.lib.stride_tricks.sliding_window_view(okp, span, axis=1)
    steps = np.arange(path_len)[::-1]  # far end of the path first
    out = np.empty((n, span), np.int32)
    per_path = np.empty((n, 8, span), np.int16) if with_paths else None
    big = np.int16(30000)
    for b0 in range(0, n, batch):
        bx, by = cx[b0:b0 + batch], cy[b0:b0 + batch]
        m = bx.size
        px = bx[:, None, None] - _SGM_DIRECTIONS[None, :, 0, None] * steps[None, None, :]  # (m, 8, K)
        py = by[:, None, None] - _SGM_DIRECTIONS[None, :, 1, None] * steps[None, None, :]
        inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
        px, py = np.clip(px, 0, w - 1), np.clip(py, 0, h - 1)
        col = px + s0 + pad_l  # window start in the padded row
        cost = np.bitwise_count(code_src[py, px][..., None] ^ dst_win[py, col])  # (m, 8, K, span) uint8
        cost[~ok_win[py, col]] = neutral
        cost = cost.astype(np.int16)
        cost[~inside] = 0  # beyond the image edge: the path starts later
        L = cost[:, :, 0, :].copy()
        mn = L.min(axis=-1, keepdims=True)
        nb = np.empty_like(L)
        for j in range(1, path_len):
            nb[..., 1:] = L[..., :-1]
            nb[..., :1] = big
            np.minimum(nb[..., :-1], L[..., 1:], out=nb[..., :-1])
            nb += np.int16(p1)
            np.minimum(nb, L, out=nb)
            np.minimum(nb, mn + np.int16(p2), out=nb)
            nb -= mn
            nb += cost[:, :, j, :]
            L, nb = nb, L
            mn = L.min(axis=-1, keepdims=True)
        out[b0:b0 + m] = L.sum(axis=1, dtype=np.int32)
        if with_paths:
            per_path[b0:b0 + m] = L
    return (out, per_path) if with_paths else out


def _prepare_templates(src: np.ndarray, guide: np.ndarray, valid_src: np.ndarray | None, xy: np.ndarray, s0: int,
                       s1: int, opts: _SearchOptions, reason: np.ndarray, min_std: float):
    """Window checks and support weights of the left windows, without the row search of :func:`_search`.

    Sets ``reason`` in place (OFF_IMAGE: the window or the whole search range off the image or
    the valid rectified area; FLAT) for points still OK.

    Returns:
        lo, hi (N,) int: the shifts ``s`` (relative to the rounded centre column) whose right window
        lies inside the image; weights (N, S*S) float32 support weights (rows summing to 1).
    """
    r = opts.r
    h, w = src.shape[:2]
    n = xy.shape[0]
    size = 2 * r + 1
    lo = np.zeros(n, np.int64)
    hi = np.zeros(n, np.int64)
    weights = np.zeros((n, size * size), np.float32)
    todo = reason == Refusal.OK
    x, y = xy[:, 0], xy[:, 1]
    with np.errstate(invalid="ignore"):
        inside = todo & ((np.floor(x - r) >= 0) & (np.ceil(x + r) <= w - 1)
                         & (np.floor(y - r) >= 0) & (np.ceil(y + r) <= h - 1))
    xi = np.where(inside, np.rint(np.where(inside, x, 0)), 0).astype(np.int64)
    lo[inside] = np.maximum(s0, r - xi[inside])
    hi[inside] = np.minimum(s1, w - 1 - r - xi[inside])
    inside &= hi - lo >= 2
    if valid_src is not None and inside.any():
        idx = np.flatnonzero(inside)
        ix = np.floor(x[idx]).astype(np.int64) - r
        iy = np.floor(y[idx]).astype(np.int64) - r
        offs = np.arange(size + 1)
        win = valid_src[iy[:, None, None] + offs[None, :, None], ix[:, None, None] + offs[None, None, :]]
        inside[idx[~win.all(axis=(1, 2))]] = False
    reason[todo & ~inside] = Refusal.OFF_IMAGE
    idx = np.flatnonzero(inside)
    if idx.size:
        offs = np.arange(-r, r + 1, dtype=np.float64)
        dx, dy = (a.reshape(1, -1) for a in np.meshgrid(offs, offs))
        px, py = x[idx, None] + dx, y[idx, None] + dy  # (M, P)
        tpl = _bilinear(src, px, py)
        flat = tpl.std(axis=1) < min_std
        reason[idx[flat]] = Refusal.FLAT
        spatial = np.exp(-np.hypot(dx, dy) / opts.gamma_space)  # (1, P)
        if opts.adaptive:
            g = tpl if guide is src else _bilinear(guide, px, py)
            centre = size * r + r
            diff = np.abs(g - g[:, centre:centre + 1])
            if diff.ndim == 3:
                diff = diff.mean(axis=2)
            wt = spatial * np.exp(-diff / opts.gamma_colour)
        else:
            wt = np.broadcast_to(np.ones_like(spatial), (idx.size, spatial.shape[1]))
        weights[idx] = (wt / wt.sum(axis=1, keepdims=True)).astype(np.float32)
    return lo, hi, weights


def _cost_minima(S: np.ndarray, valid: np.ndarray):
    """Best and second-best (local minimum more than 2 shifts away) of aggregated costs ``S`` (M, L).

    Returns:
        k (M,) int index of the minimum, parabola offset (M,) in [-0.5, 0.5], best (M,) and second (M,)
        float costs (second inf where there is no other local minimum), sec_k (M,) index of the second.
    """
    m, length = S.shape
    Sf = np.where(valid, S.astype(np.float64), np.inf)
    k = np.argmin(Sf, axis=1)
    rows = np.arange(m)
    best = Sf[rows, k]
    inf = np.full((m, 1), np.inf)
    left_n = np.concatenate([inf, Sf[:, :-1]], axis=1)
    right_n = np.concatenate([Sf[:, 1:], inf], axis=1)
    minima = (Sf < left_n) & (Sf <= right_n) & np.isfinite(Sf)
    minima &= np.abs(np.arange(length)[None, :] - k[:, None]) > 2
    masked = np.where(minima, Sf, np.inf)
    sec_k = np.argmin(masked, axis=1)
    second = masked[rows, sec_k]
    cm = Sf[rows, np.maximum(k - 1, 0)]
    cp = Sf[rows, np.minimum(k + 1, length - 1)]
    denom = cm - 2.0 * best + cp
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(np.isfinite(denom) & (denom > 0) & (k > 0) & (k < length - 1), 0.5 * (cm - cp) / denom, 0.0)
    return k, np.clip(off, -0.5, 0.5), best, second, sec_k


def _refine_robust(L: np.ndarray, R: np.ndarray, guide_r: np.ndarray | None, xy: np.ndarray, shift: np.ndarray,
                   weights: np.ndarray, r: int, iterations: int, gamma_colour: float = 12.0, slopes: bool = True,
                   vertical: bool = True, robust: float = 3.0, max_slope: float = 0.5, max_vertical: float = 1.5,
                   with_params: bool = False):
    """Robust Gauss-Newton on the shift (and the disparity's slopes, a vertical offset) maximising the
    weighted zero-mean NCC, all points at once.

    The left window ``L`` at ``xy`` is fixed; the right window is sampled (bilinear) at
    ``(x + s + a dx + b dy, y + t)`` (``dx``, ``dy`` the pixel's offset in the window): ``s`` the shift,
    ``a``, ``b`` the disparity's slopes (a plane maps a small window by such a horizontal shear, so a
    slanted surface is matched without a square window's bias; within ``+-max_slope`` px/px), ``t`` a
    vertical offset (within ``+-max_vertical``), a nuisance parameter for rows that a rectification left a
    fraction of a pixel apart. With both windows normalised to zero weighted mean and unit weighted norm,
    minimising their squared difference is maximising the weighted NCC; each step is Gauss-Newton with
    the exact derivative of the normalisation and a small damping.

    The weights are iteratively re-computed (IRLS): the left support ``weights`` (M, P), times, with
    ``guide_r``, each right-window pixel's colour likeness to the right window's centre at the current
    position (symmetric adaptive support: a foreground edge that covers part of the right window only),
    times, with ``robust`` > 0, Tukey's biweight of the pixel's residual in units of ``robust`` robust
    standard deviations (1.4826 x the median absolute residual of the window).

    Returns:
        refined shift (M,), weighted NCC at it with the final weights (M,) in [-1, 1], converged (M,)
        bool (finite and within 1 px of the start); with ``with_params`` also (M, 4) ``(s, a, b, t)``
        with the slopes ``a``, ``b`` in px per px.
    """
    m = xy.shape[0]
    chunk = 2048  # bounds the (M, P, 4) Jacobian's memory
    if m > chunk:
        parts = [_refine_robust(L, R, guide_r, xy[i:i + chunk], shift[i:i + chunk], weights[i:i + chunk], r,
                                iterations, gamma_colour, slopes, vertical, robust, max_slope, max_vertical, with_params)
                 for i in range(0, m, chunk)]
        return tuple(np.concatenate(a) for a in zip(*parts))
    offs = np.arange(-r, r + 1, dtype=np.float64)
    dx, dy = (a.reshape(1, -1) for a in np.meshgrid(offs, offs))  # (1, P)
    px, py = xy[:, 0, None] + dx, xy[:, 1, None] + dy  # (M, P)
    centre = (2 * r + 1) * r + r
    base = weights.astype(np.float64)
    tpl = _bilinear(L, px, py)  # (M, P)
    free = [0] + ([1, 2] if slopes else []) + ([3] if vertical else [])  # of (shift, a, b, t)
    eye = np.eye(len(free))
    p = np.zeros((m, 4))
    p[:, 0] = shift
    bx, by = dx / max(r, 1), dy / max(r, 1)  # slopes scaled to the window's half side

    def position(p):
        return px + p[:, 0, None] + p[:, 1, None] * bx + p[:, 2, None] * by, py + p[:, 3, None]

    def support(qx, qy, tukey):
        wt = base
        if guide_r is not None:
            g = _bilinear(guide_r, qx.astype(np.float32), qy.astype(np.float32))  # float32: weights only
            diff = np.abs(g - g[:, centre:centre + 1])
            wt = wt * np.exp(-(diff.mean(axis=2) if diff.ndim == 3 else diff) / gamma_colour)
        if tukey is not None:
            wt = wt * tukey
        return wt / (wt.sum(axis=1, keepdims=True) + 1e-300)

    tukey = None
    for _ in range(iterations):
        qx, qy = position(p)
        wt = support(qx, qy, tukey)
        sw = np.sqrt(wt)
        tz = _zero_mean(tpl, wt) * sw
        tz /= np.linalg.norm(tz, axis=1, keepdims=True) + 1e-12
        value, gx, gy = _bilinear(R, qx, qy, with_dx=True, with_dy=True)
        zc = _zero_mean(value, wt) * sw
        nrm = np.linalg.norm(zc, axis=1, keepdims=True) + 1e-12
        zn = zc / nrm
        J = np.empty((m, dx.shape[1], len(free)))  # d zn / d parameter
        for j, c in enumerate(free):
            g = gy if c == 3 else gx if c == 0 else gx * (bx if c == 1 else by)  # d window / d parameter
            g = _zero_mean(g, wt) * sw
            J[:, :, j] = g / nrm - zn * np.sum(zn * g, axis=1, keepdims=True) / nrm
        resid = zn - tz
        H = np.einsum("mpi,mpj->mij", J, J)
        H += 1e-3 * np.trace(H, axis1=1, axis2=2)[:, None, None] * eye + 1e-12 * eye
        step = -np.linalg.solve(H, np.einsum("mpi,mp->mi", J, resid)[..., None])[..., 0]
        p[:, free] += np.clip(step, -0.5, 0.5)
        p[:, 1:3] = np.clip(p[:, 1:3], -max_slope * r, max_slope * r)
        p[:, 3] = np.clip(p[:, 3], -max_vertical, max_vertical)
        if robust > 0:
            e = resid / (sw + 1e-12)  # each pixel's residual, unweighted
            u = e / (robust * 1.4826 * np.median(np.abs(e), axis=1, keepdims=True) + 1e-12)
            tukey = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0) + 1e-3
    qx, qy = position(p)
    ncc = _weighted_ncc(tpl, _bilinear(R, qx, qy), support(qx, qy, tukey))
    conv = np.all(np.isfinite(p), axis=1) & np.isfinite(ncc) & (np.abs(p[:, 0] - shift) <= 1.0)
    if with_params:
        p[:, 1:3] /= max(r, 1)
        return p[:, 0], ncc, conv, p
    return p[:, 0], ncc, conv
