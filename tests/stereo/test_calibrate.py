"""Calibration on chessboard pairs rendered from a known rig, and on OpenCV's real sample pairs."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from polenet.errors import InputError
from polenet.stereo.calibrate import (calibrate_from_corners, calibrate_stereo, detect_pairs, epipolar_distance,
                                      find_image_pairs)
from polenet.stereo.chessboard import board_points, find_corners, render_chessboard_pairs
from polenet.stereo.rig import StereoRig
from stereo_rigs import make_rig


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    rig = make_rig()
    folder = tmp_path_factory.mktemp("boards")
    render_chessboard_pairs(rig, 12, (9, 6), 0.025, folder, seed=1, supersample=2)
    return rig, folder


def test_recovers_the_rig(rendered):
    truth, folder = rendered
    res = calibrate_stereo(folder, (9, 6), 0.025)
    rig = res.rig
    assert res.missing_pairs == [] and len(res.used_pairs) == 12
    for got, want in ((rig.K1[0, 0], truth.K1[0, 0]), (rig.K1[1, 1], truth.K1[1, 1]),
                      (rig.K2[0, 0], truth.K2[0, 0]), (rig.K2[1, 1], truth.K2[1, 1]),
                      (rig.baseline, truth.baseline)):
        assert got == pytest.approx(want, rel=0.005)
    assert res.rms < 0.3
    assert set(res.per_pair_errors) == set(res.used_pairs)
    assert max(res.per_pair_errors.values()) < 0.5
    assert res.epipolar_error < 0.3
    # the rotation between the cameras within 0.1 degree
    dR = cv2.Rodrigues(rig.R @ truth.R.T)[0]
    assert np.degrees(np.linalg.norm(dR)) < 0.1


def test_corner_detection_is_subpixel(rendered):
    truth, folder = rendered
    from polenet.imageio import read_image, to_gray_u8

    corners = find_corners(to_gray_u8(read_image(folder / "left01.png")), (9, 6))
    assert corners is not None and corners.shape == (54, 2)
    # fit the board pose to the detected corners with the true intrinsics: residual well under a pixel
    ok, rvec, tvec = cv2.solvePnP(board_points((9, 6), 0.025), corners, truth.K1, truth.D1)
    proj = cv2.projectPoints(board_points((9, 6), 0.025), rvec, tvec, truth.K1, truth.D1)[0].reshape(-1, 2)
    assert np.sqrt(np.mean(np.sum((proj - corners) ** 2, axis=1))) < 0.15


def test_missing_pairs_listed_not_fatal(rendered, tmp_path):
    _, folder = rendered
    for p in folder.iterdir():
        (tmp_path / p.name).write_bytes(p.read_bytes())
    cv2.imwrite(str(tmp_path / "right03.png"), np.full((480, 640), 120, np.uint8))  # board gone
    (tmp_path / "left99.png").write_bytes((folder / "left01.png").read_bytes())  # no partner
    res = calibrate_stereo(tmp_path, (9, 6), 0.025)
    assert res.missing_pairs == ["03"]
    assert "03" not in res.used_pairs and len(res.used_pairs) == 11
    assert res.unpaired == ["left99.png"]


def test_unreadable_image_skips_its_pair(rendered, tmp_path, capsys):
    """One truncated file among the shots loses that pair only, and says which file and why."""
    from polenet.cli.main import main

    _, folder = rendered
    for p in folder.iterdir():
        (tmp_path / p.name).write_bytes(p.read_bytes())
    data = (folder / "left05.png").read_bytes()
    (tmp_path / "left05.png").write_bytes(data[: len(data) // 3])
    res = calibrate_stereo(tmp_path, (9, 6), 0.025)
    assert "05" not in res.used_pairs and len(res.used_pairs) == 11 and res.unreadable_pairs == ["05"]
    assert len(res.unreadable) == 1 and "left05.png" in res.unreadable[0]
    assert res.rms < 0.3
    rc = main(["calibrate", str(tmp_path), "--out", str(tmp_path / "calib.yaml")])
    out = capsys.readouterr().out
    assert rc == 0 and "pairs used: 11 of 12" in out
    assert any(line.startswith("unreadable, pair skipped:") and "left05.png" in line for line in out.splitlines())


def test_too_few_pairs(rendered, tmp_path):
    _, folder = rendered
    for name in ("left01.png", "right01.png", "left02.png", "right02.png"):
        (tmp_path / name).write_bytes((folder / name).read_bytes())
    with pytest.raises(InputError, match="found in 2 of 2 pairs; calibration needs at least 4") as exc:
        calibrate_stereo(tmp_path, (9, 6), 0.025)
    assert exc.value.path == str(tmp_path)
    with pytest.raises(InputError, match="no left\\*/right\\* image pairs"):
        calibrate_stereo(_empty(tmp_path), (9, 6))
    with pytest.raises(InputError, match="does not exist"):
        calibrate_stereo(tmp_path / "nope")


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_unreadable_image(tmp_path):
    (tmp_path / "left01.png").write_bytes(b"not a png")
    (tmp_path / "right01.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="left01.png: not an image"):
        calibrate_stereo(tmp_path)


def test_pairing_by_name(tmp_path):
    for name in ("left_a.jpg", "right_a.png", "Left02.PNG", "right02.png", "right03.png", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    pairs, unpaired = find_image_pairs(tmp_path)
    assert [(n, l.name, r.name) for n, l, r in pairs] == [("02", "Left02.PNG", "right02.png"),
                                                        ("_a", "left_a.jpg", "right_a.png")]
    assert unpaired == ["right03.png"]


def test_opencv_samples_at_least_as_good_as_plain_opencv(shared):
    folder = shared("opencv-stereo-chessboard")
    pairs, _ = find_image_pairs(folder)
    found, missing, size, unreadable = detect_pairs(pairs, (9, 6))
    assert unreadable == []
    assert len(found) == 13 and missing == []
    obj = [board_points((9, 6), 1.0)] * len(found)
    L = [f[1] for f in found]
    R = [f[2] for f in found]
    ours, rms, _ = calibrate_from_corners(obj, L, R, size)
    o = [x.reshape(-1, 1, 3) for x in obj]
    plain = cv2.stereoCalibrate(o, [x.reshape(-1, 1, 2) for x in L], [x.reshape(-1, 1, 2) for x in R],
                                cv2.initCameraMatrix2D(o, [x.reshape(-1, 1, 2) for x in L], size, 0), np.zeros(5),
                                cv2.initCameraMatrix2D(o, [x.reshape(-1, 1, 2) for x in R], size, 0), np.zeros(5),
                                size, flags=0)
    plain_rig = StereoRig(K1=plain[1], D1=plain[2], K2=plain[3], D2=plain[4], R=plain[5], T=plain[6], image_size=size)
    epi_ours = epipolar_distance(ours, np.concatenate(L), np.concatenate(R)).mean()
    epi_plain = epipolar_distance(plain_rig, np.concatenate(L), np.concatenate(R)).mean()
    assert rms <= plain[0] + 1e-4
    assert epi_ours <= epi_plain + 1e-4
    assert rms < 0.35 and epi_ours < 0.15  # measured: 0.305 px and 0.124 px
