"""DIR/intrinsics.json and the pixel-centre convention."""

import numpy as np
import pytest

from larpose.data.intrinsics import SEVEN_SCENES, Intrinsics
from larpose.errors import DatasetFormatError


def test_k_matrix():
    np.testing.assert_array_equal(SEVEN_SCENES.K(), [[585, 0, 320], [0, 585, 240], [0, 0, 1]])


def test_scaled_halves_focal_and_keeps_pixel_edges():
    half = SEVEN_SCENES.scaled(320, 240)
    assert half == Intrinsics(width=320, height=240, fx=292.5, fy=292.5, cx=159.75, cy=119.75)


def test_convention_pixel_centres_map_through_scaling(rng):
    # A point seen at u in the full image is seen at u' = s (u + 0.5) - 0.5 after resizing by s.
    points_n3 = np.column_stack([rng.uniform(-1, 1, 20), rng.uniform(-1, 1, 20), rng.uniform(1, 5, 20)])
    small = SEVEN_SCENES.scaled(160, 120)
    uv_full = (SEVEN_SCENES.K() @ points_n3.T).T
    uv_small = (small.K() @ points_n3.T).T
    uv_full, uv_small = uv_full[:, :2] / uv_full[:, 2:], uv_small[:, :2] / uv_small[:, 2:]
    np.testing.assert_allclose(uv_small, 0.25 * (uv_full + 0.5) - 0.5, rtol=0, atol=1e-10)


def test_round_trip(tmp_path):
    intrinsics = Intrinsics(width=320, height=240, fx=292.5, fy=291.0, cx=160.0, cy=120.0, depth_unit_m=0.0005)
    intrinsics.write(tmp_path / "intrinsics.json")
    assert Intrinsics.for_dataset(tmp_path) == intrinsics


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"width": 320, "height": 240, "fx": 1, "fy": 1, "cx": 0}', r"missing keys \['cy'\]"),
        ('{"width": 320, "height": 240, "fx": 1, "fy": 1, "cx": 0, "cy": 0, "k1": 0}', r"unknown keys \['k1'\]"),
        ('{"width": 320, "height": 240, "fx": -1, "fy": 1, "cx": 0, "cy": 0}', "fx must be positive"),
        ('{"width": 320.5, "height": 240, "fx": 1, "fy": 1, "cx": 0, "cy": 0}', "width must be a positive integer"),
        ('{"width": 320, "height": 240, "fx": NaN, "fy": 1, "cx": 0, "cy": 0}', "fx must be finite"),
        ("[320, 240]", "expected a JSON object"),
    ],
)
def test_rejects_bad_intrinsics(tmp_path, text, message):
    (tmp_path / "intrinsics.json").write_text(text)
    with pytest.raises(DatasetFormatError, match=message) as err:
        Intrinsics.for_dataset(tmp_path)
    assert err.value.path == tmp_path / "intrinsics.json"


def test_rejects_missing_and_invalid_json(tmp_path):
    with pytest.raises(DatasetFormatError, match="missing"):
        Intrinsics.for_dataset(tmp_path)
    (tmp_path / "intrinsics.json").write_text('{\n"width": 320,\n}')
    with pytest.raises(DatasetFormatError, match="invalid JSON") as err:
        Intrinsics.for_dataset(tmp_path)
    assert err.value.line == 3
