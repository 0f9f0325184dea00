"""The parameters of each config section as frozen dataclasses, their defaults the schema's.

Each class body declares the section's keys (name and type, no value); :func:`grindstack.params.
schema.from_schema` fills in the defaults from ``workflow/schemas/config.schema.yaml``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from grindstack.io import InputError
from grindstack.params.schema import StageParams, from_schema

__all__ = ["PRESETS", "AssemblyParams", "DiscoveryParams", "DissectionParams", "MeshParams", "QcParams",
           "RegisterParams", "RenderParams", "RetouchParams", "ScaleParams", "SegmentParams", "SimulateParams",
           "SuggestParams", "ThresholdParams", "TomographyParams", "VideoParams", "ViewerParams", "VolumeParams",
           "XrayParams", "resolve_preset"]


@from_schema("register")
class RegisterParams(StageParams):
    """The ``register`` section: how the photos of a run are aligned to the datum and cropped.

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

    method: str
    corner: str
    datum: int
    fallback: str
    residual_threshold_px: float
    crop: str | list[int]
    crop_margin_px: int
    intensity_reference: str
    max_angle_deg: float


@from_schema("mesh")
class MeshParams(StageParams):
    """The ``mesh`` section: how a volume becomes a cleaned, smoothed, decimated mesh in mm.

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
    tube_level : float
        Raise thin tube-like structures blurred just below the threshold by this many matrix
        sigmas before marching cubes (:func:`grindstack.mesh.tube_level.tube_raise`; off by
        itself where the volume shows no matrix noise); 0 = off.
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

    downsample: int
    keep_largest: int
    min_island_voxels: float
    min_island_mm3: float
    min_island_faces: int
    min_island_fraction: float
    keep_elongated: bool
    screen_grains: bool
    tube_level: float
    close_boundary: bool
    smooth_method: str
    smooth_iterations: int
    smooth_max_shift_voxels: float
    decimate_ratio: float
    decimate_faces: int
    decimate_max_mean_voxels: float


@from_schema("volume")
class VolumeParams(StageParams):
    """The ``volume`` section: how the registered slices become the calibrated grey volume.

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

    channel: str | list[float]
    invert: bool | str
    xy_factor: int
    z_factor: int
    flatten_sigma_px: float | str
    equalise_resampling: bool


@from_schema("threshold")
class ThresholdParams(StageParams):
    """The ``threshold`` section: the grey level of the isosurface and the figures to choose it.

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

    value: str | float
    method: str
    contact_sheet_slices: int


@from_schema("segment")
class SegmentParams(StageParams):
    """The ``segment`` section: how the fossil is told from the matrix.

    Parameters
    ----------
    method : str
        ``threshold`` (one grey level of the volume) or ``trained`` (a forest of extremely randomized trees trained
        on the retouch strokes makes the volume the fossil probability 0..255).
    samples_per_class : int
        Stroke pixels drawn (seeded) per class for training, evenly from the stroked slices.
    trees : int
        Trees of the forest (scikit-learn's ``ExtraTreesClassifier``).
    seed : int
        Seed of the sampling and of the forest.
    min_accuracy : float
        Share (0..1): a QC warning when the leave-one-slice-out accuracy of a class is below it.
    objects : dict
        ``{name: "#RRGGBB"}``: more stroke classes (trained), each its own reconstruction.
    """

    method: str
    samples_per_class: int
    trees: int
    seed: int
    min_accuracy: float
    objects: dict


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


@from_schema("render", skip_prefix="xray_")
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

    preset: str
    frames: int
    fps: float
    resolution: list[int] | None
    samples: int | None
    denoise: bool
    seed: int
    device: str
    base_colour: list[float]
    roughness: float
    background: list[float]
    shadow_catcher: bool
    elevation_deg: float
    axis: str
    direction: int
    scale_bar_mm: str | float


@from_schema("qc")
class QcParams(StageParams):
    """The ``qc`` section: the plausibility gates.

    Parameters
    ----------
    strict : bool
        An implausible result stops the run with the fix (false: a warning, the run goes on).
    """

    strict: bool


@from_schema("discovery")
class DiscoveryParams(StageParams):
    """The ``discovery`` section: how the photos of a ``raw_dir`` are found and put in order.

    Parameters
    ----------
    order : str
        ``ascending`` or ``descending`` slice order, from the last number in the file names.
    allow_gaps : bool
        Gaps in the numbering are allowed (false: a missing number is an error).
    max_image_mpx : float
        The largest image read, megapixels from its header (a larger one is refused).
    """

    order: str
    allow_gaps: bool
    max_image_mpx: float


@from_schema("scale")
class ScaleParams(StageParams):
    """The ``scale`` section: one specimen over several jobs.

    Parameters
    ----------
    slab_slices : int
        Slices per registration and volume job (rounded up to a multiple of ``z_factor``).
    one_job_mpx : float
        A photo stack of at most this many megapixels in all registers in one job.
    """

    slab_slices: int
    one_job_mpx: float


@from_schema("video")
class VideoParams(StageParams):
    """The ``video`` section: the level-equalised slice videos.

    Parameters
    ----------
    fps : float
        Frame rate, frames per second.
    max_width : int
        Frames are resized to at most this width, px (0 = keep).
    raw : bool
        Also make a video of the raw photos.
    """

    fps: float
    max_width: int
    raw: bool


@from_schema("tomography")
class TomographyParams(StageParams):
    """The ``tomography`` section: how tomographic inputs are read.

    Parameters
    ----------
    gantry_tilt : str
        A gantry-tilted DICOM series: ``correct`` (resampled onto its true geometry) or ``refuse``.
    non_finite : str
        NaN and ±inf voxels of a float volume: ``refuse`` or ``minimum`` (the lowest finite value).
    """

    gantry_tilt: str
    non_finite: str


@from_schema("retouch")
class RetouchParams(StageParams):
    """The ``retouch`` section: the retouch masks (user data, only ever read).

    Parameters
    ----------
    dir : str
        Folder of the masks, ``<dir>/<specimen>/<slice name>.png``.
    interpolate : bool
        The masks are key slices, interpolated between.
    """

    dir: str
    interpolate: bool


@from_schema("viewer")
class ViewerParams(StageParams):
    """The ``viewer`` section: the self-contained 3D viewer pages.

    Parameters
    ----------
    max_faces : int
        Faces of all objects of one page together (0 = no limit).
    orbit_faces : int
        Faces of the lighter copies drawn while the view turns (0 = always the full detail).
    slice_max_px : int
        Longer side (px) of the slice photos on the grinding plane (0 = full size).
    jpeg_quality : int
        JPEG quality of those photos, 1-95.
    """

    max_faces: int
    orbit_faces: int
    slice_max_px: int
    jpeg_quality: int


@from_schema("simulate.<*>")
class SimulateParams(StageParams):
    """An entry of the ``simulate`` section: one simulated grinding run.

    Parameters
    ----------
    seed : int
        Random seed (the same seed gives the same photos).
    n_slices : int
        Slices of the whole (unsplit) nodule.
    height, width : int
        Photo size, px.
    pixel_size_um : float
        Size of one photo pixel on the block face, µm.
    slice_spacing_um : float
        Grinding step between slices, µm.
    split : str
        ``pair`` (part + counterpart) or ``none`` (one run).
    image_format : str
        ``bmp``, ``png`` or ``jpg``.
    scenario : str
        What the photos look like (``demo``, ``blockface``, ... :func:`grindstack.simulate.simulate_run`).
    """

    seed: int
    n_slices: int
    height: int
    width: int
    pixel_size_um: float
    slice_spacing_um: float
    split: str
    image_format: str
    scenario: str


@from_schema("assemblies.<*>")
class AssemblyParams(StageParams):
    """An entry of the ``assemblies`` section: part and counterpart merged into one model.

    Parameters
    ----------
    parts : list of dict
        The parts (``part``, optional ``placement`` and ``colour``), the first the reference.
    gap_mm : float
        Material lost in the split, mm.
    icp_refine : bool
        Refine the automatic placement by ICP.
    """

    parts: list[dict]
    gap_mm: float
    icp_refine: bool


@from_schema("dissections.<*>.<*>")
class DissectionParams(StageParams):
    """An entry of ``dissections.<specimen>``: a named extra reconstruction of a specimen.

    Parameters
    ----------
    mask_dir : str or None
        Folder of the dissection's own masks.
    slices : list of int or None
        ``[first, last]`` slices kept (None: all).
    roi : list of int or None
        ``[x0, y0, x1, y1]`` region in registered-slice px (None: none).
    roi_mode : str
        ``keep`` the roi (blank the rest) or ``remove`` it.
    interpolate : bool
        The ``mask_dir``'s masks are key slices, interpolated between.
    colour : str or list of float or None
        ``#RRGGBB`` or linear ``[r, g, b]``; None: the next palette colour.
    """

    mask_dir: str | None
    slices: list[int] | None
    roi: list[int] | None
    roi_mode: str
    interpolate: bool
    colour: str | list[float] | None


@dataclasses.dataclass(frozen=True, kw_only=True)
class XrayParams(StageParams):
    """The virtual X-ray's settings. The workflow makes them from the ``render`` section
    (:meth:`grindstack.project.Project.xray_params`: every value is the section's); a caller
    outside the workflow starts from :func:`grindstack.xray.xray_settings`, the defaults: the
    ``render`` section's (the schema's), but ``gamma`` and ``resolution`` None. The dataclass
    itself declares no values (none are filled in from the schema: every field must be given).

    Parameters
    ----------
    frames, fps, axis, elevation_deg, direction
        The turntable's (``render.*``): the X-ray turns with it.
    mode, gamma, colormap
        ``render.xray_mode``, ``render.xray_gamma``, ``render.xray_colormap``; ``gamma`` None:
        the mode's own (``xray_settings``).
    resolution : list of int or None
        The turntable's frame size, px (``render.resolution``, else the preset's, made even);
        None: the video's own frame size (``xray_settings``).
    """

    section: ClassVar[str] = "render (xray)"

    frames: int
    fps: float
    mode: str
    gamma: float
    colormap: str
    axis: str
    elevation_deg: float
    direction: int
    resolution: list[int]
