"""Fuzzing the calibration reader (``StereoRig.load``) and the pole-spec reader (``PoleSpec.load``).

Property: on any file, mutated from a valid one or plain garbage, the reader either returns a valid
object or raises :class:`polenet.errors.InputError` naming the file: never another exception, never a
crash of the interpreter (OpenCV's FileStorage parser is C++ and runs in this process).
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from polenet.errors import InputError
from polenet.runtime.demo import write_demo_pair
from polenet.spec import PoleSpec
from polenet.stereo.rig import StereoRig


def fuzz(default: int) -> settings:
    """``default`` examples, or ``$POLENET_FUZZ_EXAMPLES`` for a long run."""
    n = int(os.environ.get("POLENET_FUZZ_EXAMPLES", "0") or 0) or default
    return settings(settings.get_profile("polenet-fuzz"), max_examples=n)


_TMP = tempfile.TemporaryDirectory(prefix="polenet-fuzz-")
_DIR = Path(_TMP.name)
CALIB_TEXT = (write_demo_pair(_DIR / "demo") / "calib.yaml").read_text()
SPEC_TEXT = (Path(__file__).resolve().parents[2] / "polenet" / "specs" / "japanese-concrete.yaml").read_text()

# tokens that break numbers, YAML and FileStorage in interesting ways
NASTY = ["nan", ".nan", "inf", "-.inf", "1e309", "-1e309", "1e-320", "0", "-0.", "-1", "1e6", "999999999999999999999",
         "abc", "''", "~", "null", "true", "[", "]", "{", "}", ":", "- ", "!!opencv-matrix", "!!binary", "&a", "*a",
         "%YAML 1.0", "---", "...", "\t", "\x00", "\\", "\"", "rows: 0", "cols: -3", "dt: u", "dt: x", "data: [ ]",
         "rows: 100000", "\u00e9", "\ufeff"]


def _tokens(text: str) -> list[str]:
    return re.split(r"(\s+|,|\[|\]|:)", text)


import re  # noqa: E402  (used by _tokens above)


@st.composite
def mutated_text(draw, base: str) -> str:
    """``base`` with a few edits: tokens replaced, lines dropped or duplicated, a cut, bytes inserted."""
    parts = _tokens(base)
    for _ in range(draw(st.integers(0, 4))):
        i = draw(st.integers(0, len(parts) - 1))
        parts[i] = draw(st.one_of(st.sampled_from(NASTY), st.text(max_size=6),
                                  st.floats(allow_nan=True, allow_infinity=True).map(repr)))
    text = "".join(parts)
    lines = text.splitlines(keepends=True)
    for _ in range(draw(st.integers(0, 2))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        if draw(st.booleans()):
            del lines[i]
        else:
            lines.insert(i, lines[i])
    text = "".join(lines)
    if draw(st.booleans()):
        text = text[: draw(st.integers(0, len(text)))]
    return text


def _write(data: bytes | str, name: str) -> Path:
    fd, p = tempfile.mkstemp(prefix="f-", suffix=name, dir=_DIR)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    return Path(p)


def _check_file(data: bytes | str, suffix: str, check) -> None:
    """Write ``data`` to a temporary file, run ``check`` on its path, remove the file."""
    path = _write(data, suffix)
    try:
        check(path)
    finally:
        path.unlink()


def _check_rig(path: Path) -> None:
    try:
        rig = StereoRig.load(path)
    except InputError as exc:
        assert exc.path == str(path), exc
        assert str(exc).strip() and "\n" not in str(exc), repr(str(exc))
        return
    w, h = rig.image_size
    assert w > 0 and h > 0
    for m in (rig.K1, rig.K2, rig.R, rig.T, rig.D1, rig.D2):
        assert np.all(np.isfinite(m))
    np.testing.assert_allclose(rig.R.T @ rig.R, np.eye(3), atol=1e-3)
    assert rig.baseline > 0


@fuzz(60)
@given(mutated_text(CALIB_TEXT))
def test_fuzz_calibration_mutated(text):
    _check_file(text, ".yaml", _check_rig)


@fuzz(30)
@given(st.one_of(st.binary(max_size=300), st.text(max_size=300),
                 st.binary(max_size=200).map(lambda b: b"%YAML:1.0\n" + b),
                 st.text(max_size=200).map(lambda t: "%YAML 1.2\n---\nK1: !!opencv-matrix\n" + t)))
def test_fuzz_calibration_garbage(data):
    suffix = ".yaml" if not isinstance(data, bytes) or len(data) % 3 else (".xml", ".json", ".yml")[len(data) % 3]
    _check_file(data, suffix, _check_rig)


# ------------------------------------------------------------------------------------------- pole spec
JSONISH = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(10**400), max_value=10**400)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=10,
)
NUMBERISH = st.one_of(st.floats(0.001, 5.0), st.floats(allow_nan=True, allow_infinity=True),
                      st.integers(-10, 10**400), JSONISH)


@st.composite
def spec_docs(draw):
    base = yaml.safe_load(SPEC_TEXT)
    for section, keys in (("pole", ("diameter_min_m", "diameter_max_m")),
                          ("crossarm", ("length_m", "height_m", "depth_m", "hole_diameter_m", "nut_offsets_m"))):
        for key in keys:
            choice = draw(st.integers(0, 5))
            if choice == 0:
                base[section].pop(key, None)
            elif choice == 1:
                base[section][key] = draw(NUMBERISH if key != "nut_offsets_m" else st.lists(NUMBERISH, max_size=5))
        if draw(st.integers(0, 9)) == 0:
            base[section] = draw(JSONISH)
    if draw(st.integers(0, 9)) == 0:
        base = draw(JSONISH)
    return base


def _check_spec(path: Path) -> None:
    try:
        spec = PoleSpec.load(path)
    except InputError as exc:
        assert exc.path == str(path), exc
        assert "\n" not in str(exc), repr(str(exc))
        return
    assert 0 < spec.diameter_min_m < spec.diameter_max_m <= 3.0
    arm = spec.crossarm
    for v in (arm.length_m, arm.height_m, arm.depth_m, arm.hole_diameter_m):
        assert math.isfinite(v) and v > 0
    assert all(math.isfinite(o) and abs(o) <= arm.length_m / 2 for o in arm.nut_offsets_m)
    assert isinstance(spec.name, str)


@fuzz(80)
@given(spec_docs())
def test_fuzz_pole_spec_values(doc):
    _check_file(yaml.safe_dump(doc, allow_unicode=True), ".yaml", _check_spec)


@fuzz(40)
@given(st.one_of(mutated_text(SPEC_TEXT), st.text(max_size=200), st.binary(max_size=200)))
def test_fuzz_pole_spec_text(data):
    _check_file(data, ".yaml", _check_spec)
