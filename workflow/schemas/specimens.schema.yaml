$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  One row of the specimen sheet (config/specimens.tsv, tab-separated). Empty optional
  cells fall back to config/config.yaml.
type: object
properties:
  specimen:
    type: string
    pattern: "^[A-Za-z0-9][A-Za-z0-9._-]*$"
    maxLength: 64
    description: >
      specimen id (letters, digits, '.', '_', '-'; used in output paths); at most 64
      characters, not one of the reserved names all, assemblies, benchmarks, logs, qc, simulated
    x-expected: "an id of letters, digits, '.', '_' and '-' that starts with a letter or digit (at most 64 characters)"
  raw_dir:
    type: string
    minLength: 1
    description: >
      folder of the raw photos (one image per slice), a folder holding one DICOM series, or a
      single file: multi-page TIFF, NIfTI (.nii, .nii.gz) or NRRD (.nrrd, .nhdr); DICOM, NIfTI,
      NRRD, signed/float TIFF and a TIFF without the spacing columns are read as one volume
  slice_spacing_um:
    type: number
    exclusiveMinimum: 0
    description: >
      grinding step between slices, in µm; required for photographs, optional for DICOM,
      NIfTI, NRRD and calibrated TIFF inputs (taken from the header, checked to 1 % when given)
  pixel_size_um:
    type: number
    exclusiveMinimum: 0
    description: >
      size of one photo pixel on the block face, in µm; required for photographs, optional for
      DICOM, NIfTI, NRRD and calibrated TIFF inputs (taken from the header, checked to 1 % when given)
  channel:
    type: string
    pattern: "^(red|green|blue|luminance|[0-9.]+,[0-9.]+,[0-9.]+)$"
    description: volume channel override (volume.channel; red, green, blue, luminance or weights "r,g,b")
    x-expected: "red, green, blue, luminance or three weights r,g,b (e.g. 0.5,0.5,0)"
  threshold:
    type: string
    pattern: "^(auto|-?[0-9]+(\\.[0-9]+)?)$"
    description: >
      isosurface threshold override (threshold.value; auto or a level in the volume's own units: grey level of
      photographs, HU of a CT DICOM series, the values of a NIfTI/NRRD/float TIFF)
    x-expected: "auto or a grey level (e.g. 120 or 87.5; -400 or 226 for a CT in HU)"
  segment:
    type: string
    enum: [threshold, trained]
    description: segmentation method override (segment.method; threshold or trained from the retouch strokes)
  register_method:
    type: string
    enum: [auto, fiducial, intensity, none]
    description: registration method override (register.method)
  corner:
    type: string
    enum: [auto, top-left, top-right, bottom-left, bottom-right]
    description: fiducial corner override (register.corner)
  crop:
    type: string
    pattern: "^(auto|[0-9]+,[0-9]+,[0-9]+,[0-9]+)$"
    description: crop box override "x0,y0,x1,y1" (datum-photo pixels) or auto
    x-expected: "auto or a box x0,y0,x1,y1 of four whole numbers (datum-photo pixels, e.g. 10,20,900,700)"
  xy_factor:
    type: integer
    minimum: 1
    description: volume average-down factor in x and y, px per voxel (overrides volume.xy_factor)
  z_factor:
    type: integer
    minimum: 1
    description: volume average-down factor in z, slices per voxel (overrides volume.z_factor)
  order:
    type: string
    enum: [ascending, descending]
    description: slice order override (discovery.order)
  invert:
    type: boolean
    description: volume invert override (volume.invert; true, false; false for CT, where bright is dense)
  flatten_sigma_px:
    type: number
    minimum: 0
    description: background flattening override (volume.flatten_sigma_px; Gaussian sigma in px; 0 = off, e.g. for CT)
  min_island_voxels:
    type: number
    minimum: 0
    description: mesh island floor override (mesh.min_island_voxels; voxels of the meshed volume; 0 = off)
  window:
    type: string
    pattern: "^-?[0-9]+(\\.[0-9]+)?,-?[0-9]+(\\.[0-9]+)?$"
    description: >
      display window "low,high" in the volume's units for the contact sheet and slice video of
      a tomographic input (e.g. -160,240 for HU); empty: the header's window (DICOM) or the
      0.5th-99.5th percentile of the data
    x-expected: "two levels low,high (e.g. -160,240), low below high"
  description:
    type: string
    description: free text (not used)
required: [specimen, raw_dir]
additionalProperties: false
