# Volumes in real units (TIFF for Fiji, NRRD for 3D Slicer) and the threshold.


rule volume:
    """Grey volume of one reconstruction (whole specimen or a dissection), retouched by the
    user's masks, average-down by integral factors, with the real voxel size."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        slices=f"{RES}/{{specimen}}/registered/slices",
        transforms=f"{RES}/{{specimen}}/registered/transforms.tsv",
        masks=mask_inputs,
    output:
        tif=f"{RES}/{{specimen}}/volume/{{recon}}.tif",
        nrrd=f"{RES}/{{specimen}}/volume/{{recon}}.nrrd",
        json=f"{RES}/{{specimen}}/volume/{{recon}}.json",
        provenance=f"{RES}/{{specimen}}/volume/{{recon}}.provenance.json",
    params:
        volume=lambda wc: PARAMS[wc.specimen]["volume"],
        units=lambda wc: PARAMS[wc.specimen]["units"],
        mask_dir=lambda wc: str(P.mask_dir(wc.specimen)),
        dissection=lambda wc: P.dissection(wc.specimen, wc.recon),
        code=code_digest("volume"),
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
    """Isosurface threshold (explicit or automatic), histogram and contact sheet."""
    input:
        tif=f"{RES}/{{specimen}}/volume/whole.tif",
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
        code=code_digest("volume"),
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
