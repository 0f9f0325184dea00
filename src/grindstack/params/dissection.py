"""The sheet's dissections checked against the stack they cut (a slice range and a box),
for the photographic and the tomographic volume builds both."""

from __future__ import annotations

from pathlib import Path

from grindstack.io import InputError

__all__ = ["check_dissection", "dissection_roi_px", "dissection_slice_range"]


def dissection_slice_range(name: str, slices, n_total: int) -> list[int] | None:
    """The ``[first, last]`` stack positions of a dissection, checked against the stack.

    Parameters
    ----------
    name : str
        The dissection's name (for the message).
    slices : [first, last] or None
        0-based stack positions, both included; None: the whole stack.
    n_total : int
        Positions in the full stack (kept and dropped slices).

    Raises
    ------
    InputError
        Not two integers, or not ``0 <= first <= last < n_total``.
    """
    if slices is None:
        return None
    try:
        first, last = (int(v) for v in slices)
    except (TypeError, ValueError):
        raise InputError(f"dissection {name!r}: slices must be [first, last], not {slices!r}") from None
    if not (0 <= first <= last < n_total):
        raise InputError(
            f"dissection {name!r}: slices [{first}, {last}] lie outside the stack, which has "
            f"{n_total} slices (positions 0..{n_total - 1}, first <= last)"
        )
    return [first, last]


def dissection_roi_px(name: str, roi, hw: tuple[int, int]) -> list[int] | None:
    """The ``[x0, y0, x1, y1)`` box (px of the registered slices) of a dissection, checked.

    Parameters
    ----------
    name : str
        The dissection's name (for the message).
    roi : [x0, y0, x1, y1] or None
        The box in px, x1 and y1 exclusive; None: no box.
    hw : (int, int)
        Height and width of the registered slices, px.

    Raises
    ------
    InputError
        Not four integers, an empty box or one reaching outside the slices.
    """
    if roi is None:
        return None
    h, w = hw
    try:
        x0, y0, x1, y1 = (int(v) for v in roi)
    except (TypeError, ValueError):
        raise InputError(f"dissection {name!r}: roi must be [x0, y0, x1, y1], not {roi!r}") from None
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise InputError(
            f"dissection {name!r}: roi [x0, y0, x1, y1] = [{x0}, {y0}, {x1}, {y1}] lies (partly) outside "
            f"the registered slices, which are {w}x{h} px (x in 0..{w}, y in 0..{h}, x1/y1 exclusive, "
            "x0 < x1, y0 < y1)"
        )
    return [x0, y0, x1, y1]


def check_dissection(dissection: dict, n_total: int, hw: tuple[int, int]) -> dict:
    """A dissection of the sheet, checked against the stack it cuts.

    Parameters
    ----------
    dissection : dict
        ``{"name", "mask_dir", "slices", "roi", "roi_mode"}``, optionally ``"interpolate"``
        (see :func:`grindstack.volume.build_volume`).
    n_total : int
        Positions in the full stack (kept and dropped slices).
    hw : (int, int)
        Height and width of the registered slices, px.

    Returns
    -------
    dict
        ``{"name", "mask_dir", "interpolate", "slices", "roi", "roi_mode"}``: slices ``[first, last]`` or None
        (:func:`dissection_slice_range`), roi ``[x0, y0, x1, y1]`` px or None
        (:func:`dissection_roi_px`), roi_mode ``keep`` (the default) or ``remove``.
    """
    name = dissection.get("name", "?")
    roi_mode = dissection.get("roi_mode") or "keep"
    if roi_mode not in ("keep", "remove"):
        raise InputError(f"dissection {name!r}: roi_mode must be 'keep' or 'remove', not {roi_mode!r}")
    if dissection.get("mask_dir") and not Path(dissection["mask_dir"]).is_dir():
        raise InputError(f"dissection {name!r}: mask_dir {str(dissection['mask_dir'])!r} is not a folder (the "
                         "dissection would equal the whole specimen); create it with the masks or fix the path")
    return {"name": name, "mask_dir": dissection.get("mask_dir"), "interpolate": bool(dissection.get("interpolate")),
            "slices": dissection_slice_range(name, dissection.get("slices"), n_total),
            "roi": dissection_roi_px(name, dissection.get("roi"), hw), "roi_mode": roi_mode}
