"""Stereo calibration from chessboard pairs (Zhang's method), as ``polenet calibrate`` runs it.

Steps: find the inner corners in every image (``cv2.findChessboardCorners`` + ``cv2.cornerSubPix``);
calibrate each camera on its own (``cv2.calibrateCamera``, 5-coefficient OpenCV model); then
``cv2.stereoCalibrate`` starting from those intrinsics, refining everything jointly (the default,
``refine_intrinsics=True``) or keeping the intrinsics fixed. Pairs are formed by what follows
``left``/``right`` in the file name (``left01.jpg`` with ``right01.jpg``). Pairs in which the board is
not found in both images are listed in the result, not fatal.

Units: ``square`` sets the unit of ``T`` (metres for a ``calib.yaml``); errors are pixels.
"""
from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from polenet.errors import InputError
from polenet.stereo.chessboard import board_points, find_corners
from polenet.stereo.rig import StereoRig

__all__ = ["CalibrationResult", "calibrate_stereo", "calibrate_from_corners", "detect_pairs", "epipolar_distance",
           "find_image_pairs"]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
MIN_PAIRS = 4
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-9)


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate_stereo` found.

    Attributes:
        rig: the calibrated rig (``T`` in the unit of ``square``).
        rms: RMS reprojection error over all corners of both cameras, pixels (``cv2.stereoCalibrate``).
        per_pair_errors: pair name -> RMS reprojection error of that pair (both cameras), pixels.
        missing_pairs: pair names where the board was not found in the left, the right or both images.
        used_pairs: pair names used in the calibration, in order.
        epipolar_error: mean distance of the right corners to the epipolar lines of the left ones,
            undistorted pixels.
        unpaired: image files with no partner (``left05.png`` without ``right05.png``).
        unreadable: ``"file: problem"`` for each image that could not be read; its pair was skipped,
            like a pair without the board.
        unreadable_pairs: the names of those skipped pairs.
    """

    rig: StereoRig
    rms: float
    per_pair_errors: dict[str, float]
    missing_pairs: list[str]
    used_pairs: list[str]
    epipolar_error: float = float("nan")
    unpaired: list[str] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)
    unreadable_pairs: list[str] = field(default_factory=list)


def find_image_pairs(folder: str | os.PathLike) -> tuple[list[tuple[str, Path, Path]], list[str]]:
    """Pair ``left*`` and ``right*`` images of a folder by what follows ``left``/``right`` in the name.

    Returns:
        ``(pairs, unpaired)``: ``(name, left_path, right_path)`` sorted by name (name = the part of the
        file name after ``left``, without the extension), and the file names that have no partner.

    Raises:
        InputError: the folder does not exist or is not a folder.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(folder, "folder does not exist")
    if not folder.is_dir():
        raise InputError(folder, "is not a folder")
    sides: dict[str, dict[str, Path]] = {"left": {}, "right": {}}
    for p in sorted(folder.iterdir()):
        if not p.is_file() or p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        m = re.match(r"(left|right)(.*)$", p.stem, flags=re.IGNORECASE)
        if m:
            sides[m.group(1).lower()].setdefault(m.group(2), p)
    names = sorted(set(sides["left"]) & set(sides["right"]))
    unpaired = sorted(p.name for side in sides.values() for k, p in side.items() if k not in names)
    return [(k, sides["left"][k], sides["right"][k]) for k in names], unpaired


def detect_pairs(pairs: list[tuple[str, Path, Path]], pattern: tuple[int, int]):
    """Corners of every pair; ``(found, missing, image_size, unreadable)``.

    ``found`` is a list of ``(name, left_corners, right_corners)`` ((M, 2) float32 each), ``missing``
    the names where the board was not found in both images, ``unreadable`` ``(name, InputError)`` for
    each image that could not be read (its pair is skipped: one bad file among many shots must not
    lose the calibration).

    Raises:
        InputError: images of different sizes.
    """
    from polenet.imageio import read_image, to_gray_u8

    found, missing, unreadable = [], [], []
    size = None
    for name, lp, rp in pairs:
        corners = []
        grays = []
        for p in (lp, rp):
            try:
                grays.append(to_gray_u8(read_image(p)))
            except InputError as exc:
                log.warning("pair %s skipped: %s", name, exc)
                unreadable.append((name, exc))
        if len(grays) < 2:
            continue
        for p, gray in zip((lp, rp), grays):
            if size is None:
                size = (gray.shape[1], gray.shape[0])
            elif (gray.shape[1], gray.shape[0]) != size:
                raise InputError(p, f"image is {gray.shape[1]}x{gray.shape[0]}, the others are {size[0]}x{size[1]}")
            corners.append(find_corners(gray, pattern))
        if corners[0] is None or corners[1] is None:
            side = "both images" if corners[0] is None and corners[1] is None else (
                "left image" if corners[0] is None else "right image")
            log.info("pair %s: board not found in the %s", name, side)
            missing.append(name)
            continue
        cl, cr = corners
        # findChessboardCorners may start from the opposite corner in one view: align the right with the left
        if np.dot(cl[-1] - cl[0], cr[-1] - cr[0]) < 0:
            cr = cr[::-1].copy()
        found.append((name, cl, cr))
    return found, missing, size, unreadable


def epipolar_distance(rig: StereoRig, left_uv: np.ndarray, right_uv: np.ndarray) -> np.ndarray:
    """Distance of each right point to the epipolar line of its left point, (N,) undistorted pixels."""
    from polenet.stereo.triangulate import undistort_points

    ul = undistort_points(np.asarray(left_uv, np.float64).reshape(-1, 2), rig.K1, rig.D1, P=rig.K1)
    ur = undistort_points(np.asarray(right_uv, np.float64).reshape(-1, 2), rig.K2, rig.D2, P=rig.K2)
    lines = np.concatenate([ul, np.ones((ul.shape[0], 1))], axis=1) @ rig.F.T  # (N, 3) lines in the right image
    num = np.abs(np.sum(lines[:, :2] * ur, axis=1) + lines[:, 2])
    return num / np.linalg.norm(lines[:, :2], axis=1)


def calibrate_from_corners(object_points: list[np.ndarray], left: list[np.ndarray], right: list[np.ndarray],
                           image_size: tuple[int, int], refine_intrinsics: bool = True,
                           source: str | None = None) -> tuple[StereoRig, float, np.ndarray]:
    """Zhang's method on corners already found: per-camera calibration, then stereo.

    Args:
        object_points: per view, (M, 3) float32 board points.
        left, right: per view, (M, 2) float32 corners of the left and right image.
        image_size: (width, height).
        refine_intrinsics: refine the intrinsics in ``cv2.stereoCalibrate`` (else keep the
            per-camera ones fixed).
        source: named in errors of the resulting rig.

    Returns:
        ``(rig, rms, per_view)``: the rig, the RMS reprojection error (pixels) and a (V, 2) array of
        per-view RMS errors of the left and right camera.
    """
    obj = [np.asarray(o, np.float32).reshape(-1, 1, 3) for o in object_points]
    il = [np.asarray(c, np.float32).reshape(-1, 1, 2) for c in left]
    ir = [np.asarray(c, np.float32).reshape(-1, 1, 2) for c in right]
    _, K1, D1, _, _ = cv2.calibrateCamera(obj, il, image_size, None, None, criteria=_CRITERIA)
    _, K2, D2, _, _ = cv2.calibrateCamera(obj, ir, image_size, None, None, criteria=_CRITERIA)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS if refine_intrinsics else cv2.CALIB_FIX_INTRINSIC
    out = cv2.stereoCalibrateExtended(obj, il, ir, K1, D1, K2, D2, image_size, None, None, flags=flags,
                                      criteria=_CRITERIA)
    rms, K1, D1, K2, D2, R, T = out[:7]
    per_view = np.asarray(out[11], np.float64).reshape(-1, 2)
    rig = StereoRig(K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T, image_size=tuple(image_size), source=source)
    return rig, float(rms), per_view


def calibrate_stereo(folder: str | os.PathLike, pattern: tuple[int, int] = (9, 6), square: float = 0.025,
                     refine_intrinsics: bool = True, min_pairs: int = MIN_PAIRS) -> CalibrationResult:
    """Calibrate a stereo rig from a folder of chessboard pairs.

    Args:
        folder: holds ``left*`` and ``right*`` images (PNG, JPEG, TIFF, BMP).
        pattern: (columns, rows) of inner corners.
        square: side of a square; its unit is the unit of ``T`` (metres for ``calib.yaml``).
        refine_intrinsics: refine the per-camera intrinsics jointly in ``cv2.stereoCalibrate``.
        min_pairs: fewest pairs with the board found in both images.

    Returns:
        the :class:`CalibrationResult`.

    Raises:
        InputError: no pairs in the folder, images of different sizes, or fewer than ``min_pairs``
            pairs with the board found (unreadable images skip their pair; all unreadable: the first
            one's error).
    """
    if not (np.isfinite(square) and square > 0):
        raise ValueError(f"square must be a positive size, got {square}")
    folder = Path(folder)
    pairs, unpaired = find_image_pairs(folder)
    if not pairs:
        raise InputError(folder, "no left*/right* image pairs found (e.g. left01.png with right01.png)")
    found, missing, size, unreadable = detect_pairs(pairs, pattern)
    if len(found) < min_pairs:
        if unreadable and not found and not missing:  # nothing readable at all: name the first bad file
            raise unreadable[0][1]
        why = f" ({len(unreadable)} unreadable, first: {unreadable[0][1]})" if unreadable else ""
        raise InputError(folder, f"the {pattern[0]}x{pattern[1]} board was found in {len(found)} of {len(pairs)} "
                                 f"pairs; calibration needs at least {min_pairs}{why}")
    obj = [board_points(pattern, square)] * len(found)
    left = [c for _, c, _ in found]
    right = [c for _, _, c in found]
    rig, rms, per_view = calibrate_from_corners(obj, left, right, size, refine_intrinsics, source=str(folder))
    per_pair = {name: float(np.sqrt(np.mean(per_view[i] ** 2))) for i, (name, _, _) in enumerate(found)}
    epi = float(np.mean(epipolar_distance(rig, np.concatenate(left), np.concatenate(right))))
    return CalibrationResult(rig=rig, rms=rms, per_pair_errors=per_pair, missing_pairs=missing,
                             used_pairs=[n for n, _, _ in found], epipolar_error=epi, unpaired=unpaired,
                             unreadable=[str(e) for _, e in unreadable],
                             unreadable_pairs=sorted({n for n, _ in unreadable}))
