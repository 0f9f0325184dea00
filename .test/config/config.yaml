# Small CI configuration: run with `snakemake -s Snakefile --directory .test --cores 2`.
specimens: config/specimens.tsv
simulate:
  mini:
    seed: 7
    n_slices: 28
    height: 200
    width: 240
    pixel_size_um: 40.0
    slice_spacing_um: 50.0
    split: pair
    image_format: bmp
scale:
  slab_slices: 5          # mini_part's 14 slices in 3 slabs: registration and volume run as 3 jobs each
  one_job_mpx: 0          # and registration in its five phases of jobs, though so small a stack would be one job
dissections:
  mini_part:
    head:                 # the first half of the stack, a box around the cephalon
      slices: [0, 7]
      roi: [20, 10, 140, 80]
      roi_mode: keep
assemblies:
  mini:
    parts:
      - part: mini_part
      - part: mini_counterpart
        placement: auto
    gap_mm: 0.0
    icp_refine: true
render:
  preset: preview
  frames: 4
  fps: 4
  resolution: [96, 96]
  samples: 4
