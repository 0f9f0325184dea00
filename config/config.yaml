# grindstack configuration. Every key is documented in config/README.md and validated by
# workflow/schemas/config.schema.yaml. Per-specimen overrides live in the specimen sheet.

specimens: config/specimens.tsv

# The built-in demo: simulated grinding runs made by the `simulate` rule. A specimen whose
# raw_dir lies under results/simulated/<name>/ is produced by the entry <name> here.
simulate:
  demo:
    seed: 20261213
    n_slices: 80          # slices of the whole (unsplit) nodule
    height: 420           # photo size in px
    width: 520
    pixel_size_um: 40.0
    slice_spacing_um: 40.0
    split: pair           # pair: part + counterpart, split on a plane; none: one run
    image_format: bmp     # bmp | png | jpg

# Plausibility gates: each stage checks what it made (README: "When a result looks wrong").
qc:
  strict: true            # false: implausible results are reported as warnings and the run goes on

discovery:
  order: ascending        # ascending | descending: slice order from the number in file names
  allow_gaps: false       # true: gaps in the slice numbering are allowed
  max_image_mpx: 400      # images (photos, masks) above this many megapixels are refused before decoding

register:
  method: auto            # auto | fiducial | intensity | none (auto: fiducial where a consistent corner is seen)
  corner: auto            # auto | top-left | top-right | bottom-left | bottom-right
  datum: 0                # index (0-based) of the datum slice in the ordered stack
  fallback: intensity     # intensity | none: used where edges cannot be found
  residual_threshold_px: 0.75   # slices whose fit residual exceeds this are named in the log
  crop: auto              # auto, or [x0, y0, x1, y1] in datum-photo pixels (x1, y1 exclusive)
  crop_margin_px: 6       # auto crop: distance kept from the fiducial edges
  intensity_reference: neighbour  # neighbour | datum
  max_angle_deg: 3.0      # rotation search range of the intensity method

scale:
  slab_slices: 50        # slices per registration and volume job: N jobs run one specimen on N cores or nodes
  one_job_mpx: 100       # a photo stack of at most this many megapixels in all registers in one job

video:
  fps: 12
  max_width: 800          # slice videos are resized to at most this width (px), 0 = keep
  raw: false              # also make a video of the raw photos (for checking)

volume:
  channel: red            # red | green | blue | luminance | [w_r, w_g, w_b]
  invert: auto            # true: fossil (dark calcite) becomes bright; auto: true for colour photos, false for grey (CT)
  xy_factor: 1            # integral average-down factor in x and y
  z_factor: 1             # integral average-down factor in z
  flatten_sigma_px: auto  # background flattening: Gaussian sigma in px (0 = off; auto: 25 for colour photos,
                          # off for grey stacks). Evens out
                          # lighting drift, vignetting and matrix patches, so the automatic
                          # threshold does not pick up matrix speckle; keep it well above the
                          # width of the fossil's solid parts (25 px = 1 mm at 40 um/px)
  equalise_resampling: true  # every registered slice gets the noise gain of a half-pixel warp, the datum included

tomography:               # tomographic inputs (DICOM, NIfTI, NRRD, signed or float TIFF)
  gantry_tilt: correct    # correct | refuse: a gantry-tilted DICOM series is resampled onto its true geometry
  non_finite: refuse      # refuse | minimum: NaN/inf voxels stop the job, or take the lowest finite value

threshold:
  value: auto             # auto, or a grey level of the volume
  method: yen             # yen | otsu | li | triangle (for auto)
  contact_sheet_slices: 12

segment:                  # fossil from matrix (README: "Fossil from matrix: threshold, strokes, suggestions")
  method: threshold       # threshold | trained: a classifier trained on the retouch strokes (red = matrix, green = fossil)
  samples_per_class: 20000  # trained: stroke pixels per class used for training
  trees: 14               # trained: trees of the forest (extremely randomized trees)
  seed: 0
  min_accuracy: 0.9       # trained: QC warning below this leave-one-slice-out accuracy of a class

retouch:
  dir: retouch            # masks: <dir>/<specimen>/<slice name>.png (user data, never written)
  interpolate: false      # true: masks are key slices; the slices between two get interpolated masks

# Named extra reconstructions of a specimen:
# dissections:
#   demo_part:
#     pygidium: {mask_dir: retouch/demo_part/pygidium, slices: [10, 60], roi: [x0, y0, x1, y1], roi_mode: keep,
#                interpolate: false}
dissections: {}

mesh:
  downsample: 1           # extra average-down before marching cubes
  keep_largest: 0         # keep the N largest components (0 = keep all above the floors below)
  min_island_voxels: 64   # islands enclosing fewer voxels than this are removed (the volume meshed)
  min_island_mm3: 0       # ... and islands enclosing less than this (mm³; 0 = off)
  min_island_faces: 0     # ... and islands with fewer faces than this
  min_island_fraction: 0.002  # ... and islands below this fraction of the largest one's volume
                          # (matrix speckle above the threshold; 0 = off)
  keep_elongated: true    # pieces > 6x longer than thick (detached spines, thin tubes) are kept
                          # below the floors when the volume shows fossil contrast and steady
                          # cross-sections (listed in the QC report with thumbnails);
                          # removed islands go to <recon>_removed.ply
  screen_grains: true     # compact pieces kept by size > 3 px from the body are removed when the
                          # volume shows a stray grain (<= 5 slices) or speckle (core < 3 sigma)
  tube_level: 1.5         # thin spines/tubes blurred just under the threshold are raised by this many
                          # matrix sigmas before marching cubes (off by itself without matrix noise: CT,
                          # binary; 0 = off)
  close_boundary: true    # cap the surface where it meets the volume boundary
  smooth_method: taubin   # taubin | hc | none
  smooth_iterations: 10
  smooth_max_shift_voxels: 0  # > 0: no vertex moves further than this (voxels) from marching cubes
  decimate_ratio: 0.25    # fraction of faces kept (ignored if decimate_faces > 0)
  decimate_faces: 0
  decimate_max_mean_voxels: 0.08  # error bound: keep twice the faces when decimation moves the
                          # surface further than this on average (at most twice; 0 = off)

# Part/counterpart assemblies:
# assemblies:
#   demo: {parts: [{part: demo_part}, {part: demo_counterpart, placement: auto}], gap_mm: 0}
assemblies:
  demo:
    parts:
      - part: demo_part
      - part: demo_counterpart
        placement: auto
    gap_mm: 0.0
    icp_refine: true

render:
  preset: preview         # preview | publication: sets resolution, samples, denoising
  # frames: 36            # frames per turn and playback rate, at their defaults
  # fps: 12
  #                       # optional overrides of the preset:
  # resolution: [480, 480]
  # samples: 16
  denoise: true
  seed: 0
  device: auto            # auto | cpu | gpu
  base_colour: [0.80, 0.72, 0.60]
  roughness: 0.55
  background: [0.05, 0.05, 0.06]
  shadow_catcher: false
  elevation_deg: 20
  axis: z
  direction: 1
  scale_bar_mm: auto      # auto, a length in mm, or 0 (off)
  xray_mode: fossil       # fossil (prepared like the mesh: matrix black) | mean | max
  xray_gamma: 0.7         # fossil X-ray display gamma (< 1 lifts thin, faint parts)
  xray_colormap: grey     # grey, or a matplotlib colormap (inferno, magma, bone, ...)
