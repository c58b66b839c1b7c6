"""The model palette: CIEDE2000 against the published test data, and every pair of model colours clearly
different (CIEDE2000 >= 15) for the README's models and any 12 or more models shown together."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from xtrack.pipeline.palette import (
    FIXED,
    PALETTE,
    REFERENCES,
    ciede2000,
    hex_color,
    model_colors,
    srgb_to_lab,
)

#: Sharma, Wu & Dalal (2005), Table 1: the 34 test pairs (L1, a1, b1, L2, a2, b2, CIEDE2000), chosen to
#: exercise the formula's hue wrap-around, neutral colours and the blue-region rotation
SHARMA = [
    (50.0000, 2.6772, -79.7751, 50.0000, 0.0000, -82.7485, 2.0425),
    (50.0000, 3.1571, -77.2803, 50.0000, 0.0000, -82.7485, 2.8615),
    (50.0000, 2.8361, -74.0200, 50.0000, 0.0000, -82.7485, 3.4412),
    (50.0000, -1.3802, -84.2814, 50.0000, 0.0000, -82.7485, 1.0000),
    (50.0000, -1.1848, -84.8006, 50.0000, 0.0000, -82.7485, 1.0000),
    (50.0000, -0.9009, -85.5211, 50.0000, 0.0000, -82.7485, 1.0000),
    (50.0000, 0.0000, 0.0000, 50.0000, -1.0000, 2.0000, 2.3669),
    (50.0000, -1.0000, 2.0000, 50.0000, 0.0000, 0.0000, 2.3669),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0009, 7.1792),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0010, 7.1792),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0011, 7.2195),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0012, 7.2195),
    (50.0000, -0.0010, 2.4900, 50.0000, 0.0009, -2.4900, 4.8045),
    (50.0000, -0.0010, 2.4900, 50.0000, 0.0010, -2.4900, 4.8045),
    (50.0000, -0.0010, 2.4900, 50.0000, 0.0011, -2.4900, 4.7461),
    (50.0000, 2.5000, 0.0000, 50.0000, 0.0000, -2.5000, 4.3065),
    (50.0000, 2.5000, 0.0000, 73.0000, 25.0000, -18.0000, 27.1492),
    (50.0000, 2.5000, 0.0000, 61.0000, -5.0000, 29.0000, 22.8977),
    (50.0000, 2.5000, 0.0000, 56.0000, -27.0000, -3.0000, 31.9030),
    (50.0000, 2.5000, 0.0000, 58.0000, 24.0000, 15.0000, 19.4535),
    (50.0000, 2.5000, 0.0000, 50.0000, 3.1736, 0.5854, 1.0000),
    (50.0000, 2.5000, 0.0000, 50.0000, 3.2972, 0.0000, 1.0000),
    (50.0000, 2.5000, 0.0000, 50.0000, 1.8634, 0.5757, 1.0000),
    (50.0000, 2.5000, 0.0000, 50.0000, 3.2592, 0.3350, 1.0000),
    (60.2574, -34.0099, 36.2677, 60.4626, -34.1751, 39.4387, 1.2644),
    (63.0109, -31.0961, -5.8663, 62.8187, -29.7946, -4.0864, 1.2630),
    (61.2901, 3.7196, -5.3901, 61.4292, 2.2480, -4.9620, 1.8731),
    (35.0831, -44.1164, 3.7933, 35.0232, -40.0716, 1.5901, 1.8645),
    (22.7233, 20.0904, -46.6940, 23.0331, 14.9730, -42.5619, 2.0373),
    (36.4612, 47.8580, 18.3852, 36.2715, 50.5065, 21.2231, 1.4146),
    (90.8027, -2.0831, 1.4410, 91.1528, -1.6435, 0.0447, 1.4441),
    (90.9257, -0.5406, -0.9208, 88.6381, -0.8985, -0.7239, 1.5381),
    (6.7747, -0.2908, -2.4247, 5.8714, -0.0985, -2.2286, 0.6377),
    (2.0776, 0.0795, -1.1350, 0.9033, -0.0636, -0.5514, 0.9082),
]
CLEAR = 15.0  # CIEDE2000: a difference anyone sees at a glance


@pytest.mark.parametrize("row", SHARMA, ids=[f"pair{i + 1}" for i in range(len(SHARMA))])
def test_ciede2000_matches_the_published_test_data(row):
    assert float(ciede2000(row[:3], row[3:6])) == pytest.approx(row[6], abs=5e-5)
    assert float(ciede2000(row[3:6], row[:3])) == pytest.approx(row[6], abs=5e-5)  # symmetric


def test_ciede2000_broadcasts_and_is_zero_for_equal_colours():
    a = np.array([r[:3] for r in SHARMA])
    b = np.array([r[3:6] for r in SHARMA])
    np.testing.assert_allclose(ciede2000(a, b), [r[6] for r in SHARMA], atol=5e-5)
    assert np.all(ciede2000(a, a) == 0)


def test_srgb_to_lab_reference_colours():
    np.testing.assert_allclose(srgb_to_lab([255, 255, 255]), [100, 0, 0], atol=1e-3)
    np.testing.assert_allclose(srgb_to_lab([0, 0, 0]), [0, 0, 0], atol=1e-9)
    # sRGB red, D65: L* 53.24, a* 80.09, b* 67.20 (the standard published values)
    np.testing.assert_allclose(srgb_to_lab([255, 0, 0]), [53.24, 80.09, 67.20], atol=0.01)


def _min_pair(colors) -> float:
    lab = srgb_to_lab(np.array(colors, dtype=np.float64))
    return min(float(ciede2000(lab[i], lab[j])) for i, j in itertools.combinations(range(len(lab)), 2))


def test_every_pair_of_palette_colours_differs_clearly():
    assert len(PALETTE) >= 12 and len(set(PALETTE)) == len(PALETTE)
    assert _min_pair(PALETTE) >= CLEAR
    lab = srgb_to_lab(np.array(PALETTE, dtype=np.float64))
    for name, ref in REFERENCES.items():  # ground truth, attention, backgrounds, greys
        assert ciede2000(lab, srgb_to_lab(ref)).min() >= CLEAR, name


def test_twelve_models_shown_together_get_clearly_different_colours():
    # the README's models, an arbitrary set of ablations, and a mix of both
    ablations = [f"x-track-ablation-{k}" for k in range(12)]
    for models in (list(FIXED), ablations, list(FIXED[:6]) + ablations[:6], ablations[:4] + ["cv", "x-track"]):
        colors = model_colors(models)
        assert list(colors) == models
        assert len(set(colors.values())) == len(models)
        assert _min_pair(list(colors.values())) >= CLEAR, models


def test_a_model_keeps_its_colour_whatever_is_shown_beside_it():
    alone = model_colors(["x-track-ctx"])["x-track-ctx"]
    crowd = model_colors(["cv", "my-run", "x-track", "x-track-ctx", "pretrained"])
    assert crowd["x-track-ctx"] == alone == PALETTE[0]
    assert crowd["cv"] == PALETTE[FIXED.index("cv")]
    # an unlisted model takes a free slot, the same one in any order of the names
    assert model_colors(["my-run", "cv"])["my-run"] == model_colors(["cv", "my-run"])["my-run"]
    assert model_colors(["my-run"])["my-run"] not in {PALETTE[FIXED.index(m)] for m in ("cv",)}


def test_hex_color():
    assert hex_color((255, 180, 0)) == "#ffb400"


def test_the_fixed_models_are_catalogue_names():
    # a renamed or retired model would otherwise silently lose its colour; the one row name is documented
    from xtrack.model import registry

    row_names = {"scratch-x-track-ctx"}  # docs/results.md: x-track-ctx from a random start, not a preset
    assert [m for m in FIXED if m not in row_names and m not in registry.names()] == []
    assert len(set(FIXED)) == len(FIXED) <= len(PALETTE)
