"""One colour per model, the same in the Rerun scene, every Rerun plot and every matplotlib figure.

``model_colors(models)`` gives each model of a figure or recording its colour: the models the README's
tables show (``FIXED``) always get their own slot of ``PALETTE``, so x-track-ctx is the same amber in the
demo's recording, its report and the docs figures; any other model (ablations, renamed runs) takes a free
slot, in sorted order of the names, so a set of up to ``len(PALETTE)`` models never shares a colour.

The palette was chosen for distinctness as people see it, measured by the CIEDE2000 colour difference
(``ciede2000``): every pair of its 16 colours differs by at least 18 (15 is a clearly visible difference),
each differs by at least 20 from the viewer's ground-truth white, its dark background, the road and
vehicle greys and the attention magenta, and lightness stays within L* 48-80, readable on the viewer's
near-black background and on a white page alike. ``tests/test_palette.py`` checks all of that.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

RGB = tuple[int, int, int]

#: 16 colours, sRGB 0-255; slot i of the first ``len(FIXED)`` belongs to ``FIXED[i]``
PALETTE: tuple[RGB, ...] = (
    (255, 180, 0),    # amber
    (105, 90, 255),   # violet
    (0, 210, 255),    # sky
    (225, 30, 0),     # red
    (180, 180, 105),  # khaki
    (150, 120, 165),  # mauve
    (195, 135, 120),  # rose-brown
    (0, 135, 120),    # teal
    (120, 120, 0),    # olive
    (0, 135, 195),    # blue
    (105, 210, 180),  # aquamarine
    (0, 225, 0),      # green
    (225, 180, 255),  # lilac
    (135, 180, 255),  # periwinkle
    (180, 105, 0),    # ochre
    (15, 150, 45),    # forest
)
#: the models of the README's results table, each with its own colour (``PALETTE[i]``). Listed here, not taken
#: from ``model.registry``: the order is the README table's (the figures' order and each model's colour, so
#: the published images keep theirs), the catalogue has no such order, and a row name may be no catalogue
#: entry (``scratch-x-track-ctx``); ``tests/test_palette.py`` checks the names against the catalogue
FIXED: tuple[str, ...] = (
    "x-track-ctx", "pretrained", "x-track", "x-traj", "cv", "ca", "ctra", "cs-lstm", "two-channel", "mha-lstm",
    "cs-lstm-cv", "two-channel-cv", "mha-lstm-cv", "x-track-ctx-mm", "scratch-x-track-ctx",
)
#: the ground truth in the Rerun viewer (near white on its dark background)
GROUND_TRUTH: RGB = (235, 235, 235)
#: attention lines in the viewer (no model has this hue, so they cannot be taken for a prediction)
ATTENTION: RGB = (255, 60, 255)
#: what every palette colour must stand apart from: the viewer's background and greys, white paper
REFERENCES: dict[str, RGB] = {"ground truth": GROUND_TRUTH, "attention": ATTENTION, "viewer background": (18, 18, 20),
                              "white page": (255, 255, 255), "road": (120, 120, 120), "vehicles": (170, 170, 170)}


def model_colors(models: Iterable[str]) -> dict[str, RGB]:
    """Model name -> colour for the models shown together (each distinct while there are at most
    ``len(PALETTE)``; beyond that the palette repeats)."""
    names = list(dict.fromkeys(models))
    out = {m: PALETTE[FIXED.index(m)] for m in names if m in FIXED}
    taken = {FIXED.index(m) for m in out}
    # unowned slots first, then those of fixed models not shown here
    free = [i for i in range(len(FIXED), len(PALETTE))] + [i for i in range(len(FIXED)) if i not in taken]
    for k, m in enumerate(sorted(m for m in names if m not in out)):
        out[m] = PALETTE[free[k]] if k < len(free) else PALETTE[k % len(PALETTE)]
    return {m: out[m] for m in names}


def hex_color(rgb: RGB) -> str:
    """'#rrggbb' (matplotlib)."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)


# ----------------------------------------------------------------------------------------------------
# Colour difference (why the palette is what it is).
def srgb_to_lab(rgb) -> np.ndarray:
    """CIELAB (L*, a*, b*) (..., 3) of sRGB colours (..., 3) in 0-255 (D65 white, IEC 61966-2-1 transfer)."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    m = np.array([[0.4124564, 0.3575761, 0.1804375],
                  [0.2126729, 0.7151522, 0.0721750],
                  [0.0193339, 0.1191920, 0.9503041]])
    xyz = lin @ m.T / np.array([0.95047, 1.0, 1.08883])  # relative to the D65 white
    d = 6.0 / 29.0
    f = np.where(xyz > d**3, np.cbrt(xyz), xyz / (3 * d * d) + 4.0 / 29.0)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def ciede2000(lab1, lab2) -> np.ndarray:
    """CIEDE2000 colour difference of CIELAB colours (..., 3), broadcast (k_L = k_C = k_H = 1).

    As defined by CIE 142-2001, in the notation of Sharma, Wu & Dalal, "The CIEDE2000 color-difference
    formula: implementation notes, supplementary test data, and mathematical observations", Color Res. Appl.
    30 (2005) 21-30: a* is rescaled by 1 + G for low chroma, then lightness, chroma and hue
    differences are weighted by S_L, S_C, S_H and the blue-region rotation term R_T.
    """
    lab1, lab2 = np.broadcast_arrays(np.asarray(lab1, np.float64), np.asarray(lab2, np.float64))
    l1, a1, b1 = np.moveaxis(lab1, -1, 0)
    l2, a2, b2 = np.moveaxis(lab2, -1, 0)
    c_bar = (np.hypot(a1, b1) + np.hypot(a2, b2)) / 2
    g = 0.5 * (1 - np.sqrt(c_bar**7 / (c_bar**7 + 25.0**7)))
    a1p, a2p = (1 + g) * a1, (1 + g) * a2
    c1p, c2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    # hue angles in degrees in [0, 360); 0 for a neutral colour (a' = b = 0)
    h1p = np.where((a1p == 0) & (b1 == 0), 0.0, np.degrees(np.arctan2(b1, a1p)) % 360)
    h2p = np.where((a2p == 0) & (b2 == 0), 0.0, np.degrees(np.arctan2(b2, a2p)) % 360)
    neutral = c1p * c2p == 0
    dl, dc = l2 - l1, c2p - c1p
    dh = h2p - h1p
    dh = np.where(dh > 180, dh - 360, np.where(dh < -180, dh + 360, dh))
    dh = np.where(neutral, 0.0, dh)
    d_hue = 2 * np.sqrt(c1p * c2p) * np.sin(np.radians(dh) / 2)
    l_bar, cp_bar = (l1 + l2) / 2, (c1p + c2p) / 2
    h_sum = h1p + h2p
    h_bar = np.where(np.abs(h1p - h2p) <= 180, h_sum / 2, np.where(h_sum < 360, (h_sum + 360) / 2, (h_sum - 360) / 2))
    h_bar = np.where(neutral, h_sum, h_bar)
    t = (1 - 0.17 * np.cos(np.radians(h_bar - 30)) + 0.24 * np.cos(np.radians(2 * h_bar))
         + 0.32 * np.cos(np.radians(3 * h_bar + 6)) - 0.20 * np.cos(np.radians(4 * h_bar - 63)))
    d_theta = 30 * np.exp(-(((h_bar - 275) / 25) ** 2))
    r_c = 2 * np.sqrt(cp_bar**7 / (cp_bar**7 + 25.0**7))
    s_l = 1 + 0.015 * (l_bar - 50) ** 2 / np.sqrt(20 + (l_bar - 50) ** 2)
    s_c = 1 + 0.045 * cp_bar
    s_h = 1 + 0.015 * cp_bar * t
    r_t = -np.sin(np.radians(2 * d_theta)) * r_c
    return np.sqrt((dl / s_l) ** 2 + (dc / s_c) ** 2 + (d_hue / s_h) ** 2 + r_t * (dc / s_c) * (d_hue / s_h))
