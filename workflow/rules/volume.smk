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
        # its registration slabs' folders, not registered/slices (made after every slab): the
        # slab runs while its slices are in the page cache; `volume` waits for the checks
        slices=volume_slab_registered,
        transforms=rules.register_plan.output.transforms,
        plan=rules.register_plan.output.plan,  # the crop box and the photos' size
        masks=slab_mask_inputs,
        model=lambda wc: P.segment_model(wc.specimen),  # segment.method trained: the classifier
    output:
        store=directory(layout.volume_slab()),
        provenance=layout.provenance(layout.volume_slab()),
    params:
        positions=lambda wc: P.volume_slab_bounds(wc.specimen, wc.slab),
        slab_dirs=slab_dirs,  # every registration slab's folder, in order (none: registered in one job)
        slab_size=registration_slab_size,
        volume=lambda wc: PARAMS[wc.specimen]["volume"],
        units=lambda wc: PARAMS[wc.specimen]["units"],
        mask_dir=lambda wc: str(P.mask_dir(wc.specimen)),
        interpolate=lambda wc: P.interpolates(wc.specimen),  # the dissection's own: in its entry
        dissection=lambda wc: P.dissection(wc.specimen, wc.recon),
        segment=lambda wc: PARAMS[wc.specimen]["segment"],
        segment_object=lambda wc: P.segment_object(wc.specimen, wc.recon),  # an object: its class probability
        code=code_digest("volume", script="volume_slab"),
    log:
        layout.log("volume_slab/{specimen}/{recon}/{slab}"),
    benchmark:
        layout.benchmark("volume_slab/{specimen}/{recon}/{slab}")
    threads: lambda wc: 2 if P.segment_model(wc.specimen) else 1  # trained: the prediction's threads
    priority: 10000  # before the next register_warp (common.smk warp_priority): its slices are still in the page cache
    resources:
        mem_mb=mem_mb("volume_slab"),
        runtime=runtime_min("volume_slab"),
    script:
        "../scripts/volume_slab.py"


rule segment_train:
    """segment.method trained: the classifier of one specimen from its retouch strokes (red =
    matrix, green = fossil, each of segment.objects its colour), reading only the stroked slices and their neighbours ±2; the
    model, the class counts, feature importances and leave-one-slice-out accuracy (JSON)."""
    wildcard_constraints:
        specimen=PHOTO_RE,
    input:
        slices=rules.register.output.slices,
        transforms=rules.register_plan.output.transforms,
        masks=lambda wc: P.mask_inputs(wc.specimen, "whole"),
    output:
        model=layout.segment_model(),
        json=layout.segment_training(),
    params:
        segment=lambda wc: PARAMS[wc.specimen]["segment"],
        mask_dir=lambda wc: str(P.mask_dir(wc.specimen)),
        code=code_digest("segment", script="segment_train"),
    log:
        layout.log("segment_train/{specimen}"),
    benchmark:
        layout.benchmark("segment_train/{specimen}")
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
        crop=layout.crop(),  # the registration's checks passed (its gate): the slabs do not wait for them
    output:
        zarr=directory(layout.volume()),
        tif=layout.volume_tif(),
        nrrd=layout.volume_nrrd(),
        json=layout.volume_json(),
        provenance=layout.provenance(layout.volume()),
    params:
        volume=lambda wc: PARAMS[wc.specimen]["volume"],
        units=lambda wc: PARAMS[wc.specimen]["units"],
        dissection=lambda wc: P.dissection(wc.specimen, wc.recon),
        code=code_digest("volume", script="volume"),
    log:
        layout.log("volume/{specimen}/{recon}"),
    benchmark:
        layout.benchmark("volume/{specimen}/{recon}")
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
        zarr=layout.volume(recon="whole"),
    output:
        json=layout.threshold(),
        histogram=report(
            layout.histogram(),
            caption="../report/histogram.rst",
            category="3 Threshold",
            subcategory="{specimen}",
        ),
        contact=report(
            layout.contact_sheet(),
            caption="../report/contact_sheet.rst",
            category="3 Threshold",
            subcategory="{specimen}",
        ),
        provenance=layout.provenance(layout.threshold()),
    params:
        threshold=lambda wc: PARAMS[wc.specimen]["threshold"],
        qc=config["qc"],
        qc_failed_dir=lambda wc: layout.qc_failed(wc.specimen, "threshold"),
        code=code_digest("volume", script="threshold"),
    log:
        layout.log("threshold/{specimen}"),
    benchmark:
        layout.benchmark("threshold/{specimen}")
    threads: 1
    resources:
        mem_mb=mem_mb("threshold"),
        runtime=10,
    script:
        "../scripts/threshold.py"
