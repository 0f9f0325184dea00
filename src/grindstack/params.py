"""The parameters of each stage as frozen dataclasses, built once from the validated config.

The JSON schema (``workflow/schemas/config.schema.yaml``) is the one source of the defaults and
of the allowed values; :func:`grindstack.config.specimen_params` merges the config with the
sheet's per-specimen overrides into plain dicts (what Snakemake compares to decide a rerun), and
each stage turns its dict into one of these objects with :meth:`StageParams.from_dict` and
passes it whole. A key the dataclass does not know, or a missing one, is an error there, so the
schema and the code cannot drift apart silently.

This module is at the bottom of the package: it imports nothing from grindstack but ``io``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Self

from grindstack.io import InputError


@dataclasses.dataclass(frozen=True)
class StageParams:
    """Base of the stage parameter classes: construction from and back to a plain dict."""

    #: the config section these parameters come from (for error messages)
    section: ClassVar[str] = ""

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Self:
        """Build the parameters from a stage's config dict.

        Parameters
        ----------
        values : dict
            The stage's section of :func:`grindstack.config.specimen_params` (schema defaults
            filled in).

        Raises
        ------
        InputError
            A key that this stage does not know, or one it needs that is missing.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise InputError(
                f"config section '{cls.section}' has unknown key(s) {', '.join(unknown)}: "
                f"remove them (known keys: {', '.join(sorted(names))})"
            )
        missing = sorted(f.name for f in dataclasses.fields(cls)
                         if f.name not in values and f.default is dataclasses.MISSING
                         and f.default_factory is dataclasses.MISSING)
        if missing:
            raise InputError(f"config section '{cls.section}' lacks key(s) {', '.join(missing)}: add them")
        return cls(**values)

    def as_dict(self) -> dict[str, Any]:
        """The parameters as a plain dict (for provenance records)."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class RegisterParams(StageParams):
    """The ``register`` section: how the photos of a run are aligned to the datum and cropped.

    The defaults are the schema's (a test compares them), for callers outside the workflow.

    Parameters
    ----------
    method : str
        ``auto`` (fiducial where a sample of slices shows a consistent fiducial corner, else
        intensity), ``fiducial`` (the block's two polished edges), ``intensity`` (image content)
        or ``none`` (already aligned).
    corner : str
        Where the fiducial corner lies on the block: ``auto``, ``top-left``, ``top-right``,
        ``bottom-left`` or ``bottom-right``.
    datum : int
        Index (0-based, in the stack order) of the slice the others are aligned to.
    fallback : str
        For a slice whose fiducial edges are not found: ``intensity`` (register it by content
        against its neighbour towards the datum) or ``none`` (an error).
    residual_threshold_px : float
        RMS fiducial fit residual (px) above which a slice is named as doubtful.
    crop : str or list of int
        ``auto`` or the box ``[x0, y0, x1, y1)`` in datum-photo pixels.
    crop_margin_px : int
        Inset (px) of the automatic crop from the datum's fiducial edges.
    intensity_reference : str
        Intensity method: register each slice to its ``neighbour`` towards the datum (with
        keyframes against drift) or to the ``datum`` directly.
    max_angle_deg : float
        Largest rotation (degrees) the intensity search tries, either way.
    """

    section: ClassVar[str] = "register"

    method: str = "auto"
    corner: str = "auto"
    datum: int = 0
    fallback: str = "intensity"
    residual_threshold_px: float = 0.75
    crop: str | list[int] = "auto"
    crop_margin_px: int = 6
    intensity_reference: str = "neighbour"
    max_angle_deg: float = 3.0


@dataclasses.dataclass(frozen=True)
class MeshParams(StageParams):
    """The ``mesh`` section: how a volume becomes a cleaned, smoothed, decimated mesh in mm.

    The defaults are the schema's (a test compares them), for callers outside the workflow.

    Parameters
    ----------
    downsample : int
        Average the volume down by this factor (voxels) on every axis before meshing; 1 = off.
    keep_largest : int
        Keep only the N pieces enclosing the most volume (0 = use the size floors below).
    min_island_voxels : float
        Remove islands enclosing fewer voxels than this (voxels of the volume actually meshed,
        i.e. after ``downsample``); 0 = off.
    min_island_mm3 : float
        Remove islands enclosing less than this volume (mm³); 0 = off.
    min_island_faces : int
        Remove islands with fewer triangles than this; 0 = off.
    min_island_fraction : float
        Remove islands enclosing less than this fraction (0..1) of the largest piece's volume;
        0 = off.
    keep_elongated : bool
        Keep pieces more than 6 times longer than thick (a detached spine, a thin tube)
        whatever their size (false: the size floors apply to them too).
    close_boundary : bool
        Cap the surface where the fossil meets the first/last ground slice or the crop's sides
        (a watertight, printable mesh).
    smooth_method : str
        ``taubin`` (shrink-free λ|μ smoothing), ``hc`` (HC Laplacian) or ``none``.
    smooth_iterations : int
        Smoothing passes (λ/μ step pairs for Taubin); 0 = off.
    decimate_ratio : float
        Share (0..1] of the triangles kept by the decimation (1 = no decimation), when
        ``decimate_faces`` is 0.
    decimate_faces : int
        Decimate to this many triangles instead (0 = use ``decimate_ratio``).
    """

    section: ClassVar[str] = "mesh"

    downsample: int = 1
    keep_largest: int = 0
    min_island_voxels: float = 64.0
    min_island_mm3: float = 0.0
    min_island_faces: int = 0
    min_island_fraction: float = 0.0
    keep_elongated: bool = True
    close_boundary: bool = True
    smooth_method: str = "taubin"
    smooth_iterations: int = 10
    decimate_ratio: float = 0.25
    decimate_faces: int = 0
