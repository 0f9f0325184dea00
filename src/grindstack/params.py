"""The parameters of each stage as frozen dataclasses, built once from the validated config.

The JSON schema (``workflow/schemas/config.schema.yaml``) is the one source of the defaults and
of the allowed values; :func:`grindstack.config.specimen_params` merges the config with the
sheet's per-specimen overrides into plain dicts (what Snakemake compares to decide a rerun), and
each stage turns its dict into one of these objects with :meth:`StageParams.from_dict` and
passes it whole. A key the dataclass does not know, or a missing one, is an error there, so the
schema and the code cannot drift apart silently. The registration's manual corrections file
(:func:`read_corrections`) is read here too: planning reads its drops (a volume slab's masks)
without the registration module.

This module is at the bottom of the package: it imports nothing from grindstack but ``io``.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path
from typing import Any, ClassVar, Self

from grindstack.io import InputError

__all__ = ["Correction", "MeshParams", "RegisterParams", "RenderParams", "SegmentParams", "SuggestParams",
           "ThresholdParams", "VolumeParams", "read_corrections", "resolve_preset"]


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
        Keep pieces more than 6 times longer than thick (a detached spine, a thin tube) below
        the size floors when the volume shows they are fossil (:mod:`grindstack.pieces`;
        false: the size floors apply to them too).
    screen_grains : bool
        Remove a compact piece the size floors keep when it lies away from the main body and
        the volume shows a stray grain or speckle, not fossil (seen in at most 5 slices, or a
        core < 3 matrix sigmas above the threshold: :func:`grindstack.pieces.screen_compact`);
        false: the size floors alone decide.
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
    smooth_max_shift_voxels : float
        No vertex moves further than this (voxels of the smallest side) in the smoothing; 0 = unconstrained.
    decimate_max_mean_voxels : float
        Error bound of the decimation (mean deviation, voxels of the smallest side): beyond it
        twice the faces are kept, at most twice; 0 = no bound.
    """

    section: ClassVar[str] = "mesh"

    downsample: int = 1
    keep_largest: int = 0
    min_island_voxels: float = 64.0
    min_island_mm3: float = 0.0
    min_island_faces: int = 0
    min_island_fraction: float = 0.0
    keep_elongated: bool = True
    screen_grains: bool = True
    close_boundary: bool = True
    smooth_method: str = "taubin"
    smooth_iterations: int = 10
    smooth_max_shift_voxels: float = 0.0
    decimate_ratio: float = 0.25
    decimate_faces: int = 0
    decimate_max_mean_voxels: float = 0.08


@dataclasses.dataclass(frozen=True)
class VolumeParams(StageParams):
    """The ``volume`` section: how the registered slices become the calibrated grey volume.

    The defaults are the schema's (a test compares them), for callers outside the workflow.

    Parameters
    ----------
    channel : str or list of 3 float
        The photo channel that becomes the grey: ``red``, ``green``, ``blue``, ``luminance``
        or weights ``[w_r, w_g, w_b]`` (see :func:`grindstack.imaging.to_grey`).
    invert : bool or "auto"
        Invert the grey so the fossil is bright; ``auto``: yes for colour photographs (dark
        calcite in a light matrix), no for grey stacks (CT: bright is dense).
    xy_factor : int
        Integral average-down factor in x and y (px per voxel; 1 = full resolution).
    z_factor : int
        Integral average-down factor in z (slices per voxel; 1 = every slice).
    flatten_sigma_px : float or "auto"
        Background flattening, Gaussian sigma in px of the registered slices (0 = off);
        ``auto``: :data:`grindstack.imaging.AUTO_FLATTEN_PX` for colour photographs, off for
        grey stacks.
    equalise_resampling : bool
        Filter each registered slice so its noise gain is that of a half-pixel bilinear warp
        whatever its own sub-pixel offset (:func:`grindstack.imaging.equalise_bilinear_noise`):
        the datum and every warped slice then show the same speckle.
    """

    section: ClassVar[str] = "volume"

    channel: str | list[float] = "red"
    invert: bool | str = "auto"
    xy_factor: int = 1
    z_factor: int = 1
    flatten_sigma_px: float | str = "auto"
    equalise_resampling: bool = True


@dataclasses.dataclass(frozen=True)
class ThresholdParams(StageParams):
    """The ``threshold`` section: the grey level of the isosurface and the figures to choose it.

    The defaults are the schema's (a test compares them), for callers outside the workflow.

    Parameters
    ----------
    value : "auto" or float
        Grey level of the isosurface, in the volume's grey levels (or its units: HU for a
        CT), or ``auto`` (``method``).
    method : str
        Automatic method: ``yen`` (maximum entropy; robust when the fossil is a small part of
        the block), ``otsu``, ``li`` or ``triangle``.
    contact_sheet_slices : int
        Number of slices shown on the contact sheet.
    """

    section: ClassVar[str] = "threshold"

    value: str | float = "auto"
    method: str = "yen"
    contact_sheet_slices: int = 12


@dataclasses.dataclass(frozen=True)
class SegmentParams(StageParams):
    """The ``segment`` section: how the fossil is told from the matrix.

    The defaults are the schema's (a test compares them), for callers outside the workflow.

    Parameters
    ----------
    method : str
        ``threshold`` (one grey level of the volume) or ``trained`` (a random forest trained
        on the retouch strokes makes the volume the fossil probability 0..255).
    samples_per_class : int
        Stroke pixels drawn (seeded) per class for training, evenly from the stroked slices.
    trees : int
        Trees of the random forest.
    seed : int
        Seed of the sampling and of the forest.
    min_accuracy : float
        Share (0..1): a QC warning when the leave-one-slice-out accuracy of a class is below it.
    """

    section: ClassVar[str] = "segment"

    method: str = "threshold"
    samples_per_class: int = 20000
    trees: int = 60
    seed: int = 0
    min_accuracy: float = 0.9


#: Presets. A preset supplies the values of ``samples``, ``resolution`` and ``denoise``
#: that :func:`render_turntable` is not given (None), plus light-path bounces and the
#: poster's sample count.
PRESETS: dict[str, dict] = {
    "preview": {
        "samples": 16,
        "resolution": (480, 480),
        "denoise": True,
        "max_bounces": 2,
        "poster_samples": 64,
        "denoise_prefilter": "FAST",
        "denoise_quality": "FAST",
    },
    "publication": {
        "samples": 256,
        "resolution": (1920, 1080),
        "denoise": True,
        "max_bounces": 8,
        "poster_samples": 512,
        "denoise_prefilter": "ACCURATE",
        "denoise_quality": "HIGH",
    },
}


def resolve_preset(preset: str, given: dict) -> dict:
    """The preset's values, overridden by every value in ``given`` that is not None (an
    explicit value wins even when it equals another preset's).

    Parameters
    ----------
    preset : str
        A key of :data:`PRESETS`.
    given : dict
        ``samples``, ``resolution`` (px) and ``denoise``, each None (the preset's) or a value.

    Returns
    -------
    dict of :data:`PRESETS`' keys; the resolution made even (px), the poster's samples at
    least the frames' and at most 4 times them.
    """
    if preset not in PRESETS:
        raise InputError(f"render.preset must be one of {', '.join(PRESETS)}, not {preset!r}")
    p = dict(PRESETS[preset])
    p.update({key: value for key, value in given.items() if value is not None})
    if int(p["samples"]) < 1:
        raise InputError(f"render.samples must be at least 1, not {p['samples']}")
    w, h = (int(v) for v in p["resolution"])
    if w < 16 or h < 16:
        raise InputError(f"render.resolution {w}x{h} is too small (at least 16x16 px)")
    p["resolution"] = (w + w % 2, h + h % 2)
    p["poster_samples"] = max(int(p["samples"]), min(4 * int(p["samples"]), int(p["poster_samples"])))
    return p


@dataclasses.dataclass(frozen=True)
class SuggestParams(StageParams):
    """How the suggestions are found (the shipped values; not a config section yet: every
    value reaches the rule through its ``params:``, so a change here reruns it).

    grain_radius_px : largest stray grain (px of the registered slices)
    grain_slices : a blob above the threshold on at most this many consecutive slices is a grain
    ghost_depth : how many slices beneath a ghost may come from
    ghost_drop : a ghost is at least this share of the fossil-matrix contrast fainter than the fossil beneath
    ghost_faint : a ghost grows over the above-threshold pixels fainter than this share of the contrast
    halo_contrast : a halo loss is at least this share of the contrast above its surroundings
    halo_seed : ... and reaches this share somewhere in its piece of the slice
    background_px : Gaussian scale (px) of the local surroundings
    """

    section: ClassVar[str] = "suggest"

    grain_radius_px: float = 4.0
    grain_slices: int = 2
    ghost_depth: int = 3
    ghost_drop: float = 0.2
    ghost_faint: float = 0.65
    halo_contrast: float = 0.25
    halo_seed: float = 0.4
    background_px: float = 8.0


@dataclasses.dataclass(frozen=True)
class RenderParams(StageParams):
    """The turntable's keys of the ``render`` section: how Blender Cycles renders the meshes.

    The section's ``xray_*`` keys are the virtual X-ray's (:meth:`grindstack.project.Project.
    render_params` leaves them out). The defaults are the schema's (a test compares them), for
    callers outside the workflow.

    Parameters
    ----------
    preset : str
        ``preview`` (16 samples, 480x480 px) or ``publication`` (256 samples, 1920x1080 px,
        deeper light paths, a 512-sample poster); supplies ``resolution`` and ``samples`` where
        they are None (:data:`PRESETS`).
    frames : int
        Frames per full turn; frame ``i`` is at ``direction * 360 * i / frames`` degrees.
    fps : float
        Playback rate of the video, frames per second.
    resolution : list of int or None
        ``[width, height]`` of the frames, px (made even); None: the preset's.
    samples : int or None
        Cycles path-tracing samples per pixel; None: the preset's.
    denoise : bool
        OpenImageDenoise on the rendered frames.
    seed : int
        Cycles noise seed.
    device : str
        ``auto`` (a GPU if Cycles finds one, else the CPU), ``cpu`` or ``gpu`` (the schema's
        choices); outside the workflow also a backend name (``grindstack.render.select_device``).
    base_colour : list of float
        Material colour of a single mesh (of the first part when the parts have no colours),
        linear ``[r, g, b]``, 0-1 each.
    roughness : float
        Principled BSDF roughness, 0-1 (subsurface weight is 0).
    background : list of float
        World colour seen behind the model, linear ``[r, g, b]``, 0-1 each.
    shadow_catcher : bool
        A ground plane under the bounding sphere that shows only the shadows.
    elevation_deg : float
        Camera elevation above the turning plane, degrees.
    axis : str
        Rotation axis of the turn in the mesh's frame: ``x``, ``y`` or ``z``.
    direction : int
        Turning direction, 1 or -1 (the opposite way).
    scale_bar_mm : str or float
        Scale bar burned into the frames and the poster (bottom left): ``auto`` (a round length
        near a fifth to a quarter of the model's largest extent), a length in mm, or 0 (off).
    """

    section: ClassVar[str] = "render"

    preset: str = "preview"
    frames: int = 36
    fps: float = 12
    resolution: list[int] | None = None
    samples: int | None = None
    denoise: bool = True
    seed: int = 0
    device: str = "auto"
    base_colour: list[float] = dataclasses.field(default_factory=lambda: [0.8, 0.72, 0.6])
    roughness: float = 0.55
    background: list[float] = dataclasses.field(default_factory=lambda: [0.05, 0.05, 0.06])
    shadow_catcher: bool = False
    elevation_deg: float = 20
    axis: str = "z"
    direction: int = 1
    scale_bar_mm: str | float = "auto"


# ----------------------------------------------------------------------------- corrections


@dataclasses.dataclass(frozen=True)
class Correction:
    """A manual correction: an extra rigid transform (about the image centre) composed
    after the automatic one, and/or dropping the slice."""

    dx_px: float = 0.0
    dy_px: float = 0.0
    angle_deg: float = 0.0
    drop: bool = False


_TRUE = {"1", "true", "yes", "y"}
_FALSE = {"0", "false", "no", "n", ""}


def read_corrections(path: Path, names: list[str]) -> dict[str, Correction]:
    """Read a manual-corrections TSV.

    Columns: ``slice`` (the slice name = file stem), and any of ``dx_px``, ``dy_px``,
    ``angle_deg`` (numbers, default 0), ``drop`` (0/1 or true/false, default 0). Lines
    starting with ``#`` are comments.

    Raises
    ------
    InputError
        Naming the file, the row and the problem: a missing ``slice`` column, an unknown
        column, a slice name that is not in the stack, a duplicate, a bad number.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: corrections file does not exist; fix register.corrections or create it")
    known = set(names)
    allowed = {"slice", "dx_px", "dy_px", "angle_deg", "drop"}
    with open(path, newline="", encoding="utf-8-sig") as fh:
        lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        return {}
    reader = csv.DictReader(lines, delimiter="\t")
    cols = [c.strip() for c in (reader.fieldnames or [])]
    if "slice" not in cols:
        raise InputError(f"{path}: the header has no 'slice' column (columns: {', '.join(cols)}); "
                         "the first line must be: slice<TAB>dx_px<TAB>dy_px<TAB>angle_deg<TAB>drop")
    extra = [c for c in cols if c not in allowed]
    if extra:
        raise InputError(f"{path}: unknown column(s) {', '.join(extra)}; allowed: {', '.join(sorted(allowed))}")
    out: dict[str, Correction] = {}
    for rowno, row in enumerate(reader, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in row.items() if k is not None}
        name = row.get("slice", "")
        if name not in known:
            near = [n for n in names if n.lower() == name.lower()]
            hint = f" (did you mean {near[0]}?)" if near else f" (slices are named like {names[0]})"
            raise InputError(f"{path}: row {rowno}: slice {name!r} is not in the stack{hint}")
        if name in out:
            raise InputError(f"{path}: row {rowno}: slice {name!r} is listed twice; keep one row per slice")
        vals = {}
        for key in ("dx_px", "dy_px", "angle_deg"):
            txt = row.get(key, "") or "0"
            try:
                v = float(txt)
            except ValueError:
                raise InputError(f"{path}: row {rowno} ({name}): {key} {txt!r} is not a number") from None
            if not math.isfinite(v):
                raise InputError(f"{path}: row {rowno} ({name}): {key} {txt!r} is not a finite number")
            vals[key] = v
        drop_txt = row.get("drop", "").lower()
        if drop_txt in _TRUE:
            drop = True
        elif drop_txt in _FALSE:
            drop = False
        else:
            raise InputError(f"{path}: row {rowno} ({name}): drop {row.get('drop')!r} must be 0/1 or true/false")
        out[name] = Correction(vals["dx_px"], vals["dy_px"], vals["angle_deg"], drop)
    return out
