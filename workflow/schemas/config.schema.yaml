$schema: "https://json-schema.org/draft/2020-12/schema"
description: grindstack configuration (config/config.yaml); see config/README.md
type: object
definitions:
  rgb:
    type: array
    items: {type: number, minimum: 0, maximum: 1}
    minItems: 3
    maxItems: 3
  box:
    type: array
    items: {type: integer, minimum: 0}
    minItems: 4
    maxItems: 4
properties:
  specimens:
    type: string
    description: path of the specimen sheet (TSV)
  simulate:
    type: object
    description: simulated grinding runs (the demo), by name
    additionalProperties:
      type: object
      description: >-
        one simulated grinding run; its photos and truth go to results/simulated/<name>/
        {part,counterpart}/ (or whole/)
      properties:
        seed: {type: integer, minimum: 0, description: random seed (the same seed gives the same photos)}
        n_slices: {type: integer, minimum: 4, description: "slices of the whole (unsplit) nodule; split: pair shares them between part and counterpart"}
        height: {type: integer, minimum: 64, description: "photo height, px"}
        width: {type: integer, minimum: 64, description: "photo width, px"}
        pixel_size_um: {type: number, exclusiveMinimum: 0, description: "size of one photo pixel on the block face, µm"}
        slice_spacing_um: {type: number, exclusiveMinimum: 0, description: "grinding step between slices, µm"}
        split: {type: string, enum: [pair, none], default: pair, description: "pair: part + counterpart (split on a plane); none: one run"}
        image_format: {type: string, enum: [bmp, png, jpg], default: bmp, description: "file format of the photos: bmp, png or jpg"}
        scenario:
          type: string
          enum: [demo, blockface, filled, tube, uneven, artefacts, spines]
          default: demo
          description: >-
            what the photos look like: demo (the nodule with a polished fiducial corner);
            blockface (a large pink specimen in a clear embedding block with rough curved sides,
            a moving numbered card, a dark frame border, no fiducial; needs split none);
            filled (a solid fossil filling ~65 % of the block); tube (the demo plus a separate
            thin helical tube of radius 1.5 px); uneven (the demo under a 40 % lighting ramp
            and a strong vignette); artefacts (the demo's fossil with the seed paper's three
            artefacts at strengths where one threshold fails: a strong reduction halo,
            ghosts through translucent calcite, bluish pyrite grains);
            spines (the demo fossil with six thin spines of radius
            1.6 px on its margin and the thin helical tube, no reduction halo)
      required: [seed, n_slices, height, width, pixel_size_um, slice_spacing_um]
      additionalProperties: false
  qc:
    type: object
    description: plausibility gates (every stage checks what it made)
    properties:
      strict:
        type: boolean
        default: true
        description: >
          true: an implausible result (crop < 25 % of the photo, > 50 % of voxels above the threshold,
          the mesh is the block, ...) stops the run with the fix; false: it is reported as a warning
          and the run goes on
    additionalProperties: false
    default: {}
  discovery:
    type: object
    description: how the photos of a raw_dir are found and put in order
    properties:
      order: {type: string, enum: [ascending, descending], default: ascending, description: "slice order from the (last) number in the file names: ascending or descending"}
      allow_gaps: {type: boolean, default: false, description: "true: gaps in the slice numbering are allowed; false: a missing number is an error"}
      max_image_mpx:
        type: number
        exclusiveMinimum: 0
        default: 400
        description: >-
          the largest image read, megapixels (width x height from its header): a photo, mask or page
          above it is refused before it is decoded (a corrupt file or a decompression bomb)
    additionalProperties: false
  register:
    type: object
    description: registration of every slice onto the datum slice, and the common crop
    properties:
      method:
        type: string
        enum: [auto, fiducial, intensity, none]
        default: auto
        description: >
          auto: fiducial where a sample of slices shows a consistent fiducial corner, else
          intensity (the decision and its figures are logged and kept in crop.json); fiducial: the
          polished edges (strict); intensity: image content; none: already aligned
      corner:
        type: string
        enum: [auto, top-left, top-right, bottom-left, bottom-right]
        default: auto
        description: which corner of the block holds the two polished fiducial faces (auto - found from the photos)
      datum: {type: integer, minimum: 0, default: 0, description: "index of the datum slice, 0-based in stack order (0 = the first)"}
      fallback:
        type: string
        enum: [intensity, none]
        default: intensity
        description: "where the fiducial edges cannot be found: intensity (register by image content) or none (an error)"
      residual_threshold_px: {type: number, exclusiveMinimum: 0, default: 0.75, description: "slices whose edge-fit residual exceeds this (px) are named in the log"}
      crop:
        oneOf:
          - {type: string, enum: [auto]}
          - {$ref: "#/definitions/box"}
        default: auto
        description: >-
          the common crop box: auto, or [x0, y0, x1, y1] in datum-photo px (x1, y1 exclusive);
          an explicit box that leaves the image on any slice is an error
      crop_margin_px: {type: integer, minimum: 0, default: 6, description: "auto crop: distance kept from the fiducial edges, px"}
      intensity_reference:
        type: string
        enum: [neighbour, datum]
        default: neighbour
        description: "intensity method: register each slice to the previous one (neighbour, with drift control) or to the datum"
      max_angle_deg: {type: number, minimum: 0, maximum: 45, default: 3.0, description: "intensity method: rotation search range, ± degrees"}
    additionalProperties: false
  scale:
    type: object
    description: splitting one specimen over several jobs (registration and volume run one job per slab of slices)
    properties:
      slab_slices: {type: integer, minimum: 1, default: 50, description: "slices per registration and volume job (a slab; rounded up to a multiple of the specimen's volume.z_factor)"}
      one_job_mpx: {type: number, minimum: 0, default: 100, description: "a photo stack of at most this many megapixels in all (slices × photo pixels) registers in one job (register_single) even when it spans several slabs: below it the jobs' start-up costs more than the slabs save (0 = only a stack that fits one slab)"}
    additionalProperties: false
    default: {}
  video:
    type: object
    description: the level-equalised slice videos (results/<specimen>/video/)
    properties:
      fps: {type: number, exclusiveMinimum: 0, default: 12, description: "slice-video frame rate, frames per second"}
      max_width: {type: integer, minimum: 0, default: 800, description: "slice videos are resized to at most this width, px (0 = keep)"}
      raw: {type: boolean, default: false, description: "also make results/<specimen>/video/raw.mp4 of the raw photos"}
    additionalProperties: false
  volume:
    type: object
    description: the grey volume built from the registered, retouched slices
    properties:
      channel:
        oneOf:
          - {type: string, enum: [red, green, blue, luminance]}
          - {type: array, items: {type: number, minimum: 0}, minItems: 3, maxItems: 3}
        default: red
        description: "the photo channel that becomes the volume's grey: red, green, blue, luminance or weights [w_r, w_g, w_b]"
      invert:
        oneOf: [{type: boolean}, {type: string, enum: [auto]}]
        default: auto
        description: >
          invert the grey so the fossil is bright; auto: true for colour photographs (dark
          calcite in a light matrix), false for grey stacks (CT: bright is dense)
      xy_factor: {type: integer, minimum: 1, default: 1, description: "integral average-down factor in x and y, px per voxel (1 = full resolution)"}
      z_factor: {type: integer, minimum: 1, default: 1, description: "integral average-down factor in z, slices per voxel (1 = every slice)"}
      flatten_sigma_px:
        oneOf: [{type: number, minimum: 0}, {type: string, enum: [auto]}]
        default: auto
        description: >
          background flattening, Gaussian sigma in px (0 = off); auto: 25 for colour
          photographs, off for grey stacks
      equalise_resampling:
        type: boolean
        default: true
        description: >
          filter each registered slice so its noise gain equals a half-pixel bilinear warp's,
          whatever its own sub-pixel offset (the datum and warped slices then show the same
          speckle); off without sub-pixel registration (method none, tomographic inputs)
    additionalProperties: false
  tomography:
    type: object
    description: how tomographic inputs (DICOM series, NIfTI, NRRD, signed or float TIFF) are read
    properties:
      gantry_tilt:
        type: string
        enum: [correct, refuse]
        default: correct
        description: >
          a gantry-tilted DICOM series (slice positions moving in the image plane, off the
          slice normal): correct (each slice shifted in its plane onto the true geometry; the
          angle is logged and recorded in the volume JSON) or refuse (an error naming the angle)
      non_finite:
        type: string
        enum: [refuse, minimum]
        default: refuse
        description: >
          NaN and ±inf voxels of a float volume: refuse (an error naming their count) or
          minimum (set to the volume's lowest finite value, logged and recorded)
    additionalProperties: false
    default: {}
  threshold:
    type: object
    description: the grey level of the isosurface and the figures to choose it
    properties:
      value:
        oneOf:
          - {type: string, enum: [auto]}
          - {type: number}
        default: auto
        description: "grey level of the isosurface (in the volume's grey levels), or auto (threshold.method)"
      method:
        type: string
        enum: [yen, otsu, li, triangle]
        default: yen
        description: "automatic method: yen (maximum entropy; robust when the fossil is a small part of the block), otsu, li, triangle"
      contact_sheet_slices: {type: integer, minimum: 1, maximum: 64, default: 12, description: number of slices shown on the contact sheet}
    additionalProperties: false
  segment:
    type: object
    description: how the fossil is told from the matrix (README "Fossil from matrix")
    properties:
      method:
        type: string
        enum: [threshold, trained]
        default: threshold
        description: "threshold (one grey level of the volume) or trained (a classifier trained on the retouch strokes: red = matrix, green = fossil; the volume is the fossil probability 0-255, threshold 128 unless set)"
      samples_per_class: {type: integer, minimum: 100, maximum: 1000000, default: 20000, description: "trained: stroke pixels drawn (seeded) per class for training, evenly from the stroked slices"}
      trees: {type: integer, minimum: 1, maximum: 1000, default: 14, description: "trained: trees of the forest (extremely randomized trees)"}
      seed: {type: integer, minimum: 0, default: 0, description: "trained: seed of the sampling and the forest"}
      min_accuracy: {type: number, minimum: 0, maximum: 1, default: 0.9, description: "trained: QC warning when the leave-one-slice-out accuracy of a class is below this share"}
      objects:
        type: object
        default: {}
        description: >-
          trained: more stroke classes, name -> stroke colour "#RRGGBB" (sRGB); pixels of that colour
          (each channel within 55 of it, the red/green strokes' tolerance) are samples of the
          object, and each object becomes a reconstruction (its class probability 0-255, mesh,
          turntable in its colour, objects.glb, viewer) like a dissection
        propertyNames:
          pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$"
          not: {enum: [whole, objects, matrix, fossil]}
          x-expected: "a name of letters, digits, '_' and '-' that starts with a letter or digit (not whole, objects, matrix or fossil)"
        additionalProperties: {type: string, pattern: "^#[0-9A-Fa-f]{6}$", x-expected: "a colour #RRGGBB", description: "the object's stroke colour, #RRGGBB (sRGB), also its colour in the turntable, objects.glb and the viewer"}
    additionalProperties: false
  retouch:
    type: object
    description: the retouch masks painted over registered slices (user data, only ever read)
    properties:
      dir: {type: string, default: retouch, description: "folder of the masks: <dir>/<specimen>/<slice name>.png"}
      interpolate:
        type: boolean
        default: false
        description: >
          the masks are key slices: a slice between two painted ones without a mask of its own
          gets one interpolated from them (shape-based, piece by piece; red and green separately)
    additionalProperties: false
  dissections:
    type: object
    description: specimen -> dissection name -> definition
    additionalProperties:
      type: object
      description: the dissections of one specimen (a specimen of the sheet), by name (not whole or objects)
      propertyNames:
        pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$"
        not: {enum: [whole, objects]}
        x-expected: "a name of letters, digits, '_' and '-' that starts with a letter or digit (not whole or objects: mesh/objects.glb holds them all)"
      additionalProperties:
        type: object
        description: a named extra reconstruction (volume, mesh, renders) of the specimen
        properties:
          mask_dir: {type: string, description: "folder of the dissection's own masks, applied on top of the specimen's (it must exist; not in results/ or .snakemake/)"}
          slices:
            type: array
            items: {type: integer, minimum: 0}
            minItems: 2
            maxItems: 2
            description: "[first, last] slices kept, 0-based, inclusive (default: all)"
          roi:
            $ref: "#/definitions/box"
            description: "[x0, y0, x1, y1] region in registered-slice px, x1, y1 exclusive (default: none)"
          roi_mode: {type: string, enum: [keep, remove], default: keep, description: "keep the roi (blank the rest) or remove it"}
          interpolate: {type: boolean, default: false, description: "the mask_dir's masks are key slices, interpolated between (as retouch.interpolate)"}
          colour:
            description: >-
              the dissection's colour in objects.glb, the viewer and its turntable: "#RRGGBB"
              (sRGB, as a colour picker gives it) or [r, g, b] linear 0..1 (like
              render.base_colour); default the next colour of the colour-blind-safe palette
              (grindstack.palette: Okabe-Ito orange, sky blue, bluish green, ...)
            oneOf:
              - {type: string, pattern: "^#[0-9A-Fa-f]{6}$", x-expected: "a colour #RRGGBB"}
              - {$ref: "#/definitions/rgb"}
        additionalProperties: false
  viewer:
    type: object
    description: the self-contained 3D viewer pages (results/<specimen>/viewer.html, results/assemblies/<name>/viewer.html)
    properties:
      max_faces:
        type: integer
        minimum: 0
        default: 300000
        description: >-
          faces of all objects of one page together; the objects are decimated for the page
          (in proportion to their size) so it stays light; 0 = no limit
      orbit_faces:
        type: integer
        minimum: 0
        default: 20000
        description: >-
          faces (all objects together) of the lighter copies the page draws while the view
          turns, so it stays fluid with software WebGL; the full detail returns when it stops;
          0 = always draw the full detail
      slice_max_px:
        type: integer
        minimum: 0
        default: 512
        description: longer side (px) of the slice photos shown on the grinding plane (JPEG); 0 = full size
      jpeg_quality:
        type: integer
        minimum: 1
        maximum: 95
        default: 80
        description: JPEG quality of the slice photos
    additionalProperties: false
  mesh:
    type: object
    description: the isosurface mesh in mm (cleaned, smoothed, decimated)
    properties:
      downsample: {type: integer, minimum: 1, default: 1, description: "extra integral average-down factor before marching cubes, voxels (1 = none)"}
      keep_largest: {type: integer, minimum: 0, default: 0, description: "keep the N largest components (0 = all above the island floors)"}
      min_island_voxels:
        type: number
        minimum: 0
        default: 64
        description: >
          islands enclosing fewer voxels than this (of the volume actually meshed) are removed
          (kept in <recon>_removed.ply and listed in the stats); 0 = off
      min_island_mm3: {type: number, minimum: 0, default: 0.0, description: "islands enclosing less than this (mm³) are removed; 0 = off"}
      min_island_faces: {type: integer, minimum: 0, default: 0, description: "islands with fewer faces are removed; 0 = off"}
      min_island_fraction:
        type: number
        minimum: 0
        maximum: 1
        default: 0.0
        description: islands enclosing less than this fraction of the largest piece's volume are removed; 0 = off
      keep_elongated:
        type: boolean
        default: true
        description: >
          keep pieces more than 6 times longer than thick (a detached spine, a thin tube) below the
          size floors when the volume shows they are fossil (contrast against the matrix, steady
          cross-sections; listed with thumbnails in the QC report) (false: the size floors apply to them too)
      screen_grains:
        type: boolean
        default: true
        description: >
          remove a compact piece kept by size that lies more than 3 px from the main body when the
          volume shows a stray grain or speckle, not fossil (seen in at most 5 slices, or a core less
          than 3 matrix sigmas above the threshold; listed with thumbnails in the QC report) (false:
          the size floors alone decide)
      tube_level:
        type: number
        minimum: 0
        default: 1.5
        description: >
          raise thin tube-like structures blurred just below the threshold (narrow per-slice ridges
          within this many matrix sigmas under it, in runs through 2 or more slices that touch a body
          piece) by this many matrix sigmas before marching cubes; the island rules judge the volume
          itself. Off by itself on a volume without a matrix noise and partial-volume range (binary,
          quantised, CT: the guard in the mesh stats); 0 = off
      close_boundary: {type: boolean, default: true, description: "cap the surface where it meets the volume boundary (watertight for printing)"}
      smooth_method: {type: string, enum: [taubin, hc, none], default: taubin, description: "taubin, hc (both shrink-free) or none"}
      smooth_iterations: {type: integer, minimum: 0, default: 10, description: number of smoothing steps}
      smooth_max_shift_voxels: {type: number, minimum: 0, default: 0.0, description: "smoothing moves no vertex further than this from where marching cubes put it (voxels of the smallest side; 0 = unconstrained)"}
      decimate_ratio: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.25, description: "fraction of faces kept by decimation (ignored when decimate_faces > 0)"}
      decimate_faces: {type: integer, minimum: 0, default: 0, description: "target face count of decimation (overrides decimate_ratio when > 0)"}
      decimate_max_mean_voxels: {type: number, minimum: 0, default: 0.08, description: "error bound of decimation: when the decimated surface lies on average further than this (voxels of the smallest side) from the smoothed one, twice the faces are kept (at most twice); 0 = no bound"}
    additionalProperties: false
  assemblies:
    type: object
    description: part/counterpart assemblies, by name (results/assemblies/<name>/)
    propertyNames:
      pattern: "^[A-Za-z0-9][A-Za-z0-9._-]*$"
      x-expected: "a name of letters, digits, '.', '_' and '-' that starts with a letter or digit (it is a folder of results/assemblies/ and a page title)"
    additionalProperties:
      type: object
      description: one assembly of different grinding runs, merged into one model
      properties:
        parts:
          type: array
          minItems: 2
          description: >-
            the parts (at least 2, each a different grinding run); the first is the reference
            the others are placed against
          items:
            type: object
            properties:
              part: {type: string, description: "a specimen of the sheet, or <specimen>/<dissection>"}
              placement:
                oneOf:
                  - {type: string, enum: [auto, identity]}
                  - type: object
                    properties:
                      mirror: {type: string, enum: [none, x, y, z], description: "mirror across this axis (none, also when left out: no mirror)"}
                      rotate_deg: {type: array, items: {type: number}, minItems: 3, maxItems: 3, description: "rotation about x, y, z, degrees (left out: 0, 0, 0)"}
                      translate_mm: {type: array, items: {type: number}, minItems: 3, maxItems: 3, description: "translation along x, y, z, mm (left out: 0, 0, 0)"}
                    additionalProperties: false
                description: >-
                  auto (matched to the reference at the split faces), identity, or a manual
                  {mirror, rotate_deg, translate_mm}; by position: identity for the first part,
                  auto for the others
              colour:
                $ref: "#/definitions/rgb"
                description: "render colour [r, g, b], 0-1 each (default: the next colour of the part palette)"
            required: [part]
            additionalProperties: false
        gap_mm: {type: number, minimum: 0, default: 0, description: "material lost in the split between the faces, mm"}
        icp_refine: {type: boolean, default: true, description: refine the automatic placement by ICP}
      required: [parts]
      additionalProperties: false
  render:
    type: object
    description: Blender Cycles turntables and the virtual X-rays that turn with them
    properties:
      preset:
        type: string
        enum: [preview, publication]
        default: preview
        description: >-
          preview (16 samples, 480x480 px) or publication (256 samples, 1920x1080 px): supplies
          samples and resolution where they are not set (grindstack.params.PRESETS)
      frames: {type: integer, minimum: 1, default: 36, description: frames per full turn (turntable and X-ray)}
      fps: {type: number, exclusiveMinimum: 0, default: 12, description: "playback rate of the turntable and X-ray videos, frames per second"}
      resolution:
        type: array
        items: {type: integer, minimum: 16}
        minItems: 2
        maxItems: 2
        description: >-
          [width, height] of the frames, px; no fixed default: when not set, render.preset's
          (preview 480x480, publication 1920x1080)
      samples:
        type: integer
        minimum: 1
        description: "Cycles samples per pixel; no fixed default: when not set, render.preset's (preview 16, publication 256)"
      denoise: {type: boolean, default: true, description: OpenImageDenoise on the rendered frames}
      seed: {type: integer, minimum: 0, default: 0, description: Cycles random seed}
      device: {type: string, enum: [auto, cpu, gpu], default: auto, description: "auto (GPU via OptiX/CUDA when present, else CPU), cpu or gpu"}
      base_colour:
        type: array
        items: {type: number, minimum: 0, maximum: 1}
        minItems: 3
        maxItems: 3
        default: [0.8, 0.72, 0.6]
        description: "material colour of a single mesh, [r, g, b], 0-1 each"
      roughness: {type: number, minimum: 0, maximum: 1, default: 0.55, description: "material roughness, 0-1"}
      background:
        type: array
        items: {type: number, minimum: 0, maximum: 1}
        minItems: 3
        maxItems: 3
        default: [0.05, 0.05, 0.06]
        description: "background colour, [r, g, b], 0-1 each (dark grey)"
      shadow_catcher: {type: boolean, default: false, description: a shadow-catcher ground plane under the model}
      elevation_deg: {type: number, minimum: -90, maximum: 90, default: 20, description: "camera elevation above the turning plane, degrees"}
      axis: {type: string, enum: [x, y, z], default: z, description: "rotation axis of the turn, in the mesh's frame"}
      direction: {type: integer, enum: [-1, 1], default: 1, description: "turning direction: 1 or -1 (the opposite way)"}
      scale_bar_mm:
        oneOf:
          - {type: string, enum: [auto]}
          - {type: number, minimum: 0}
        default: auto
        description: "scale bar burned into the frames: auto, a length in mm, or 0 (off)"
      xray_mode:
        type: string
        enum: [fossil, mean, max]
        default: fossil
        description: >-
          virtual X-ray: fossil (the volume prepared like the mesh: matrix black, the fossil's
          thickness as brightness), mean or max (of the whole grey volume)
      xray_gamma:
        type: number
        exclusiveMinimum: 0
        maximum: 10
        default: 0.7
        description: >-
          display gamma of the fossil X-ray, (projection / full scale)^gamma; below 1 lifts the
          thin, faint parts (mean and max are shown linearly)
      xray_colormap:
        type: string
        default: grey
        description: X-ray colours, grey or a matplotlib colormap name (inferno, magma, bone, ...)
    additionalProperties: false
required: [specimens]
additionalProperties: false
