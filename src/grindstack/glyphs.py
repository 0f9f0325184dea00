"""The 5x7 pixel font of the labels burned into pictures (the scale bars of the turntables and
X-rays, the simulator's slice card): :func:`text_mask`.

Apart from :mod:`grindstack.imaging` so that a job that only burns in a label (the turntable's
parent process, through :mod:`grindstack.framing`) does not import scipy.ndimage and
scikit-image with the image steps (~0.6 s of CPU at start-up).

Layer: a foundation; imports numpy only.
"""

from __future__ import annotations

import numpy as np

__all__ = ["text_mask"]

# 5x7 pixel font of the burned-in labels (scale bars, the simulator's slice card)
_GLYPHS = {
    "0": ["01110", "10001", "10011", "10101", "11001", "10001", "01110"],
    "1": ["00100", "01100", "00100", "00100", "00100", "00100", "01110"],
    "2": ["01110", "10001", "00001", "00010", "00100", "01000", "11111"],
    "3": ["11111", "00010", "00100", "00010", "00001", "10001", "01110"],
    "4": ["00010", "00110", "01010", "10010", "11111", "00010", "00010"],
    "5": ["11111", "10000", "11110", "00001", "00001", "10001", "01110"],
    "6": ["00110", "01000", "10000", "11110", "10001", "10001", "01110"],
    "7": ["11111", "00001", "00010", "00100", "01000", "01000", "01000"],
    "8": ["01110", "10001", "10001", "01110", "10001", "10001", "01110"],
    "9": ["01110", "10001", "10001", "01111", "00001", "00010", "01100"],
    ".": ["00000", "00000", "00000", "00000", "00000", "01100", "01100"],
    "m": ["00000", "00000", "11010", "10101", "10101", "10101", "10101"],
    " ": ["000"] * 7,
}


def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """Boolean bitmap of ``text`` (digits, '.', 'm', ' ') in a 5x7 font, 1 px spacing."""
    cols = []
    for ch in text:
        g = _GLYPHS.get(ch)
        if g is None:
            raise ValueError(f"no glyph for {ch!r}")
        cols.append(np.array([[c == "1" for c in row] for row in g]))
        cols.append(np.zeros((7, 1), bool))
    m = np.concatenate(cols[:-1], axis=1) if cols else np.zeros((7, 0), bool)
    return np.kron(m, np.ones((scale, scale), bool))
