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
      properties:
        seed: {type: integer, minimum: 0}
        n_slices: {type: integer, minimum: 4}
        height: {type: integer, minimum: 64}
        width: {type: integer, minimum: 64}
        pixel_size_um: {type: number, exclusiveMinimum: 0}
        slice_spacing_um: {type: number, exclusiveMinimum: 0}
        split: {type: string, enum: [pair, none], default: pair, description: "pair: part + counterpart; none: one run"}
        image_format: {type: string, enum: [bmp, png, jpg], default: bmp, description: format of the photos}
        scenario:
          type: string
          enum: [demo, blockface, filled, tube, uneven]
          default: demo
          description: >-
            what the photos look like: demo (the nodule with a polished fiducial corner);
            blockface (a large pink specimen in a clear embedding block with rough curved sides,
            a moving numbered card, a dark frame border, no fiducial; needs split none);
            filled (a solid fossil filling ~65 % of the block); tube (the demo plus a separate
            thin helical tube of radius 1.5 px); uneven (the demo under a 40 % lighting ramp
            and a strong vignette)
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
    properties:
      order: {type: string, enum: [ascending, descending], default: ascending}
      allow_gaps: {type: boolean, default: false}
    additionalProperties: false
  register:
    type: object
    properties:
      method:
        type: string
        enum: [auto, fiducial, intensity, none]
        default: auto
        description: >
          auto: fiducial where a sample of slices shows a consistent fiducial corner, else
          intensity (the decision and its figures are logged and kept in crop.json); fiducial: the
          polished edges (strict); intensity: image content; none: already aligned
      corner: {type: string, enum: [auto, top-left, top-right, bottom-left, bottom-right], default: auto}
      datum: {type: integer, minimum: 0, default: 0}
      fallback: {type: string, enum: [intensity, none], default: intensity}
      residual_threshold_px: {type: number, exclusiveMinimum: 0, default: 0.75}
      crop:
        oneOf:
          - {type: string, enum: [auto]}
          - {$ref: "#/definitions/box"}
        default: auto
      crop_margin_px: {type: integer, minimum: 0, default: 6}
      intensity_reference: {type: string, enum: [neighbour, datum], default: neighbour}
      max_angle_deg: {type: number, minimum: 0, maximum: 45, default: 3.0}
    additionalProperties: false
  video:
    type: object
    properties:
      fps: {type: number, exclusiveMinimum: 0, default: 12}
      max_width: {type: integer, minimum: 0, default: 800}
      raw: {type: boolean, default: false}
    additionalProperties: false
  volume:
    type: object
    properties:
      channel:
        oneOf:
          - {type: string, enum: [red, green, blue, luminance]}
          - {type: array, items: {type: number, minimum: 0}, minItems: 3, maxItems: 3}
        default: red
      invert:
        oneOf: [{type: boolean}, {type: string, enum: [auto]}]
        default: auto
        description: >
          invert the grey so the fossil is bright; auto: true for colour photographs (dark
          calcite in a light matrix), false for grey stacks (CT: bright is dense)
      xy_factor: {type: integer, minimum: 1, default: 1}
      z_factor: {type: integer, minimum: 1, default: 1}
      flatten_sigma_px:
        oneOf: [{type: number, minimum: 0}, {type: string, enum: [auto]}]
        default: auto
        description: >
          background flattening, Gaussian sigma in px (0 = off); auto: 25 for colour
          photographs, off for grey stacks
    additionalProperties: false
  threshold:
    type: object
    properties:
      value:
        oneOf:
          - {type: string, enum: [auto]}
          - {type: number}
        default: auto
      method: {type: string, enum: [yen, otsu, li, triangle], default: yen}
      contact_sheet_slices: {type: integer, minimum: 1, maximum: 64, default: 12}
    additionalProperties: false
  retouch:
    type: object
    properties:
      dir: {type: string, default: retouch}
    additionalProperties: false
  dissections:
    type: object
    description: specimen -> dissection name -> definition
    additionalProperties:
      type: object
      propertyNames:
        pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$"
        not: {const: whole}
        x-expected: "a name of letters, digits, '_' and '-' that starts with a letter or digit (not whole)"
      additionalProperties:
        type: object
        properties:
          mask_dir: {type: string}
          slices: {type: array, items: {type: integer, minimum: 0}, minItems: 2, maxItems: 2}
          roi: {$ref: "#/definitions/box"}
          roi_mode: {type: string, enum: [keep, remove], default: keep}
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
    properties:
      downsample: {type: integer, minimum: 1, default: 1}
      keep_largest: {type: integer, minimum: 0, default: 0}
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
          keep pieces more than 6 times longer than thick (a detached spine, a thin tube) whatever
          their size (false: the size floors apply to them too)
      close_boundary: {type: boolean, default: true}
      smooth_method: {type: string, enum: [taubin, hc, none], default: taubin}
      smooth_iterations: {type: integer, minimum: 0, default: 10}
      decimate_ratio: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.25}
      decimate_faces: {type: integer, minimum: 0, default: 0}
    additionalProperties: false
  assemblies:
    type: object
    additionalProperties:
      type: object
      properties:
        parts:
          type: array
          minItems: 2
          items:
            type: object
            properties:
              part: {type: string}
              placement:
                oneOf:
                  - {type: string, enum: [auto, identity]}
                  - type: object
                    properties:
                      mirror: {type: string, enum: [none, x, y, z]}
                      rotate_deg: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
                      translate_mm: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
                    additionalProperties: false
              colour: {$ref: "#/definitions/rgb"}
            required: [part]
            additionalProperties: false
        gap_mm: {type: number, minimum: 0, default: 0}
        icp_refine: {type: boolean, default: true}
      required: [parts]
      additionalProperties: false
  render:
    type: object
    properties:
      preset: {type: string, enum: [preview, publication], default: preview}
      frames: {type: integer, minimum: 1}
      fps: {type: number, exclusiveMinimum: 0}
      resolution: {type: array, items: {type: integer, minimum: 16}, minItems: 2, maxItems: 2}
      samples: {type: integer, minimum: 1}
      denoise: {type: boolean, default: true}
      seed: {type: integer, minimum: 0, default: 0}
      device: {type: string, enum: [auto, cpu, gpu], default: auto}
      base_colour: {$ref: "#/definitions/rgb"}
      roughness: {type: number, minimum: 0, maximum: 1, default: 0.55}
      background: {$ref: "#/definitions/rgb"}
      shadow_catcher: {type: boolean, default: false}
      elevation_deg: {type: number, minimum: -90, maximum: 90, default: 20}
      axis: {type: string, enum: [x, y, z], default: z}
      direction: {type: integer, enum: [-1, 1], default: 1}
      scale_bar_mm:
        oneOf:
          - {type: string, enum: [auto]}
          - {type: number, minimum: 0}
        default: auto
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
