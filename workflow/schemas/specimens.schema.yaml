$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  One row of the specimen sheet (config/specimens.tsv, tab-separated). Empty optional
  cells fall back to config/config.yaml.
type: object
properties:
  specimen:
    type: string
    pattern: "^[A-Za-z0-9][A-Za-z0-9._-]*$"
    description: specimen id (letters, digits, '.', '_', '-'; used in output paths)
  raw_dir:
    type: string
    minLength: 1
    description: folder of the raw photos (one image per slice) or of one multi-page TIFF
  slice_spacing_um:
    type: number
    exclusiveMinimum: 0
    description: grinding step between slices, in µm
  pixel_size_um:
    type: number
    exclusiveMinimum: 0
    description: size of one photo pixel on the block face, in µm
  channel:
    type: string
    pattern: "^(red|green|blue|luminance|[0-9.]+,[0-9.]+,[0-9.]+)$"
    description: volume channel override (red, green, blue, luminance or weights "r,g,b")
  threshold:
    type: string
    pattern: "^(auto|[0-9]+(\\.[0-9]+)?)$"
    description: isosurface threshold override (auto or a grey level)
  register_method:
    type: string
    enum: [fiducial, intensity, none]
    description: registration method override
  corner:
    type: string
    enum: [auto, top-left, top-right, bottom-left, bottom-right]
    description: fiducial corner override
  crop:
    type: string
    pattern: "^(auto|[0-9]+,[0-9]+,[0-9]+,[0-9]+)$"
    description: crop box override "x0,y0,x1,y1" (datum-photo pixels) or auto
  xy_factor:
    type: integer
    minimum: 1
    description: volume average-down factor in x/y override
  z_factor:
    type: integer
    minimum: 1
    description: volume average-down factor in z override
  order:
    type: string
    enum: [ascending, descending]
    description: slice order override
  description:
    type: string
    description: free text (not used)
required: [specimen, raw_dir, slice_spacing_um, pixel_size_um]
additionalProperties: false
