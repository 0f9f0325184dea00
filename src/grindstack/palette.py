"""Object colours that stay readable for colour-blind viewers.

The palette is a light stone (the turntable's long-standing base colour, used for the
``whole`` reconstruction and an assembly's reference part) followed by the seven colours
of Okabe & Ito (2008), "Color Universal Design": orange, sky blue, bluish green, yellow,
blue, vermillion and reddish purple, which stay distinct under protanopia, deuteranopia
and tritanopia. Black, the eighth Okabe–Ito colour, is left out: a black object on the
viewer's dark background disappears.

Colours are given as sRGB hex (as published) and handed to renderers and glTF as linear
RGB floats in 0..1 (glTF's ``baseColorFactor`` and Blender's material colours are linear).
"""

from __future__ import annotations

import re

import numpy as np

from grindstack.io import InputError

__all__ = ["linear_to_hex", "object_colours", "palette_colour", "xray_colormap_lut"]

#: sRGB hex of the palette, in order: stone, then Okabe–Ito without black.
PALETTE_HEX = (
    "#E7DDCB",  # stone: linear (0.80, 0.72, 0.60), the render's base colour
    "#E69F00",  # orange
    "#56B4E9",  # sky blue
    "#009E73",  # bluish green
    "#F0E442",  # yellow
    "#0072B2",  # blue
    "#D55E00",  # vermillion
    "#CC79A7",  # reddish purple
)

_HEX = re.compile(r"^#?([0-9a-fA-F]{6})$")


def srgb_to_linear(value: float) -> float:
    """One sRGB channel (0..1) to linear light (0..1), the IEC 61966-2-1 curve.

    Parameters
    ----------
    value : float
        sRGB-encoded channel value in 0..1.
    """
    if value <= 0.04045:
        return value / 12.92
    return ((value + 0.055) / 1.055) ** 2.4


def linear_to_srgb(value: float) -> float:
    """One linear channel (0..1) to sRGB encoding (0..1).

    Parameters
    ----------
    value : float
        Linear-light channel value in 0..1.
    """
    value = min(max(float(value), 0.0), 1.0)
    if value <= 0.0031308:
        return value * 12.92
    return 1.055 * value ** (1 / 2.4) - 0.055


def hex_to_linear(hex_colour: str) -> tuple[float, float, float]:
    """``#RRGGBB`` (sRGB) to linear RGB floats in 0..1.

    Parameters
    ----------
    hex_colour : str
        Six hexadecimal digits, with or without a leading ``#``.
    """
    m = _HEX.match(str(hex_colour).strip())
    if not m:
        raise ValueError(f"colour {hex_colour!r} is not #RRGGBB")
    digits = m.group(1)
    return tuple(round(srgb_to_linear(int(digits[i : i + 2], 16) / 255.0), 4) for i in (0, 2, 4))


def linear_to_hex(rgb) -> str:
    """Linear RGB floats (0..1) to ``#rrggbb`` (sRGB), e.g. for a web page.

    Parameters
    ----------
    rgb : sequence of 3 floats
        Linear-light red, green and blue in 0..1.
    """
    return "#" + "".join(f"{round(linear_to_srgb(c) * 255):02x}" for c in list(rgb)[:3])


#: The palette as linear RGB floats (for Blender materials and glTF).
#: The stone entry is exactly the render's base colour (0.80, 0.72, 0.60).
PALETTE = ((0.80, 0.72, 0.60),) + tuple(hex_to_linear(h) for h in PALETTE_HEX[1:])


def palette_colour(index: int) -> tuple[float, float, float]:
    """The ``index``-th palette colour (linear RGB 0..1), cycling past the end.

    Parameters
    ----------
    index : int
        0 for the first object (stone), 1.. for the next ones.
    """
    return PALETTE[int(index) % len(PALETTE)]


def parse_colour(value) -> tuple[float, float, float]:
    """A configured colour as linear RGB floats: ``#RRGGBB`` (sRGB, as colour pickers give
    it) or ``[r, g, b]`` linear floats in 0..1 (like ``render.base_colour``).

    Parameters
    ----------
    value : str or sequence of 3 floats
        The colour from the config.
    """
    if isinstance(value, str):
        return hex_to_linear(value)
    rgb = [float(c) for c in value]
    if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
        raise ValueError(f"colour {value!r} is not [r, g, b] with each in 0..1")
    return tuple(rgb)


def object_colours(names: list[str], configured: dict | None = None, first=None) -> dict[str, tuple]:
    """A colour for every object of a specimen (linear RGB 0..1), in order.

    Parameters
    ----------
    names : list of str
        Object names in order (``whole`` first, then the dissections).
    configured : dict, optional
        ``{name: colour}`` given in the config (``#RRGGBB`` or ``[r, g, b]``); the others
        take the palette colour of their position.
    first : sequence of 3 floats, optional
        Linear colour of the first object when it has none configured (the render's
        ``base_colour``); default the palette's stone.
    """
    configured = configured or {}
    out = {}
    for i, name in enumerate(names):
        if configured.get(name) is not None:
            out[name] = parse_colour(configured[name])
        elif i == 0 and first is not None:
            out[name] = tuple(float(c) for c in first)
        else:
            out[name] = palette_colour(i)
    return out


def xray_colormap_lut(name: str | None) -> np.ndarray | None:
    """(256, 3) uint8 RGB table of a matplotlib colormap, or None for ``grey``/``gray``."""
    if name is None or str(name).lower() in ("grey", "gray", "greys_r", "gray_r"):
        return None

    import matplotlib  # on first use: the workflow's planning checks a colormap only when one is set

    try:
        cmap = matplotlib.colormaps[str(name)]
    except KeyError:
        raise InputError(
            f"render.xray_colormap {name!r} is not a matplotlib colormap; use grey or one such as inferno, "
            "magma, viridis, bone, hot (https://matplotlib.org/stable/users/explain/colors/colormaps.html)"
        ) from None
    return (np.asarray(cmap(np.linspace(0.0, 1.0, 256)))[:, :3] * 255.0 + 0.5).astype(np.uint8)
