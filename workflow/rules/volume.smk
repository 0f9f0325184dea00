# Volumes in real units, built slab by slab: one volume_slab job per slab of the stack
# (Project.slab_positions), joined by the volume job into the OME-Zarr (chunked, multiscale:
# threshold and mesh read it), the TIFF (Fiji) and the NRRD (3D Slicer), and the threshold.


rule volume_slab:
    """The slices of one slab of the grey volume (stack positions [a, b), a whole number of z
    blocks), retouched by the user's masks (interpolated between key masks where asked: the
    nearest key mask on each side is an input too), averaged down by integral factors; a
    dropped slice at the slab's edge is filled from its neighbours in the next slab."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
        slab=r"\d{4}",
    input:
        slices=f"{RES}/{{specimen}}/registered/slices",
        transforms=f"{RES}/{{specimen}}/registered/transforms.tsv",
        crop=f"{RES}/{{specimen}}/registered/crop.json",
        masks=slab_mask_inputs,
        model=lambda wc: P.segment_model(wc.specimen),  # segment.method trained: the classifier
    output:
        store=directory(f"{RES}/{{specimen}}/volume/slabs/{{recon}}/{{slab}}.zarr"),
        provenance=f"{RES}/{{specimen}}/volume/slabs/{{recon}}/{{slab}}.provenance.json",
    params:
        positions=lambda wc: P.volume_slab_bounds(wc.specimen, wc.slab),
        volume=lambda wc: PARAMS[wc.specimen]["volume"],
        units=lambda wc: PARAMS[wc.specimen]["units"],
        mask_dir=lambda wc: str(P.mask_dir(wc.specimen)),
        interpolate=lambda wc: P.interpolates(wc.specimen),  # the dissection's own: in its entry
        dissection=lambda wc: P.dissection(wc.specimen, wc.recon),
        segment=lambda wc: PARAMS[wc.specimen]["segment"],
        code=code_digest("volume", script="volume_slab"),
    log:
        f"{RES}/logs/volume_slab/{{specimen}}/{{recon}}/{{slab}}.log",
    benchmark:
        f"{RES}/benchmarks/volume_slab/{{specimen}}/{{recon}}/{{slab}}.tsv"
    threads: lambda wc: 2 if P.segment_model(wc.specimen) else 1  # trained: the prediction's threads
    resources:
        mem_mb=mem_mb("volume_slab"),
        runtime=runtime_min("volume_slab"),
    script:
        "../scripts/volume_slab.py"


rule segment_train:
    """segment.method trained: the classifier of one specimen from its retouch strokes (red =
    matrix, green = fossil), reading only the stroked slices and their neighbours ±2; the
    model, the class counts, feature importances and leave-one-slice-out accuracy (JSON)."""
    wildcard_constraints:
        specimen=PHOTO_RE,
    input:
        slices=f"{RES}/{{specimen}}/registered/slices",
        transforms=f"{RES}/{{specimen}}/registered/transforms.tsv",
        masks=lambda wc: P.mask_inputs(wc.specimen, "whole"),
    output:
        model=f"{RES}/{{specimen}}/segment/model.joblib",
        json=f"{RES}/{{specimen}}/segment/train.json",
    params:
        segment=lambda wc: PARAMS[wc.specimen]["segment"],
        mask_dir=lambda wc: str(P.mask_dir(wc.specimen)),
        code=code_digest("segment", script="segment_train"),
    log:
        f"{RES}/logs/segment_train/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/segment_train/{{specimen}}.tsv"
    threads: 2
    resources:
        mem_mb=mem_mb("segment_train"),
        runtime=runtime_min("segment_train"),
    script:
        "../scripts/segment_train.py"


rule volume:
    """Grey volume of one reconstruction (whole specimen or a dissection) from its slabs: the
    OME-Zarr (levels averaged down by 2), and the TIFF and NRRD streamed from it."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        slabs=volume_slab_stores,
    output:
        zarr=directory(f"{RES}/{{specimen}}/volume/{{recon}}.ome.zarr"),
        tif=f"{RES}/{{specimen}}/volume/{{recon}}.tif",
        nrrd=f"{RES}/{{specimen}}/volume/{{recon}}.nrrd",
        json=f"{RES}/{{specimen}}/volume/{{recon}}.json",
        provenance=f"{RES}/{{specimen}}/volume/{{recon}}.provenance.json",
    params:
        volume=lambda wc: PARAMS[wc.specimen]["volume"],
        units=lambda wc: PARAMS[wc.specimen]["units"],
        dissection=lambda wc: P.dissection(wc.specimen, wc.recon),
        code=code_digest("volume", script="volume"),
    log:
        f"{RES}/logs/volume/{{specimen}}/{{recon}}.log",
    benchmark:
        f"{RES}/benchmarks/volume/{{specimen}}/{{recon}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("volume"),
        runtime=runtime_min("volume"),
    script:
        "../scripts/volume.py"


rule threshold:
    """Isosurface threshold (explicit or automatic), histogram and contact sheet, from the
    OME-Zarr volume read a few slices at a time."""
    input:
        zarr=f"{RES}/{{specimen}}/volume/whole.ome.zarr",
    output:
        json=f"{RES}/{{specimen}}/threshold/threshold.json",
        histogram=report(
            f"{RES}/{{specimen}}/threshold/histogram.png",
            caption="../report/histogram.rst",
            category="3 Threshold",
            subcategory="{specimen}",
        ),
        contact=report(
            f"{RES}/{{specimen}}/threshold/contact_sheet.png",
            caption="../report/contact_sheet.rst",
            category="3 Threshold",
            subcategory="{specimen}",
        ),
        provenance=f"{RES}/{{specimen}}/threshold/threshold.provenance.json",
    params:
        threshold=lambda wc: PARAMS[wc.specimen]["threshold"],
        qc=config["qc"],
        qc_failed_dir=lambda wc: f"{RES}/{wc.specimen}/qc/failed/threshold",
        code=code_digest("volume", script="threshold"),
    log:
        f"{RES}/logs/threshold/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/threshold/{{specimen}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("threshold"),
        runtime=10,
    script:
        "../scripts/threshold.py"
