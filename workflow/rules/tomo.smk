# Tomographic inputs (DICOM series, NIfTI, NRRD, signed or float multi-page TIFF): read once
# into the calibrated volume, in its own type and units, with the spacing from the header.
# They are not registered (one aligned volume); photographs go through register.smk and
# volume.smk instead (the rules' specimen wildcards keep the two apart).


rule tomo_volume:
    """A tomographic input to the volume of one reconstruction (whole or a dissection's
    slices and roi): spacing from the header (checked against the sheet), values kept."""
    wildcard_constraints:
        specimen=TOMO_RE,
    input:
        raw=raw_inputs,
    output:
        zarr=directory(f"{RES}/{{specimen}}/volume/{{recon}}.ome.zarr"),
        tif=f"{RES}/{{specimen}}/volume/{{recon}}.tif",
        nrrd=f"{RES}/{{specimen}}/volume/{{recon}}.nrrd",
        json=f"{RES}/{{specimen}}/volume/{{recon}}.json",
        provenance=f"{RES}/{{specimen}}/volume/{{recon}}.provenance.json",
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        volume=lambda wc: PARAMS[wc.specimen]["volume"],
        units=lambda wc: PARAMS[wc.specimen]["units"],
        register_method=lambda wc: PARAMS[wc.specimen]["register"]["method"],
        window=lambda wc: TOMO[wc.specimen]["window"],
        tomography=lambda wc: PARAMS[wc.specimen]["tomography"],
        dissection=lambda wc: P.dissection(wc.specimen, wc.recon),
        code=code_digest("tomo_volume", script="tomo_volume"),
    log:
        f"{RES}/logs/tomo_volume/{{specimen}}/{{recon}}.log",
    benchmark:
        f"{RES}/benchmarks/tomo_volume/{{specimen}}/{{recon}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("tomo_volume"),
        runtime=runtime_min("tomo_volume"),
    script:
        "../scripts/tomo_volume.py"


rule tomo_video:
    """Video of a tomographic volume's slices through its display window."""
    wildcard_constraints:
        specimen=TOMO_RE,
    input:
        tif=f"{RES}/{{specimen}}/volume/whole.tif",
    output:
        video=report(
            f"{RES}/{{specimen}}/video/slices.mp4",
            caption="../report/slice_video.rst",
            category="2 Slices",
            subcategory="{specimen}",
        ),
        provenance=f"{RES}/{{specimen}}/video/slices.provenance.json",
    params:
        video=lambda wc: PARAMS[wc.specimen]["video"],
        code=code_digest("video", script="tomo_video"),
    log:
        f"{RES}/logs/tomo_video/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/tomo_video/{{specimen}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("tomo_video"),
        runtime=runtime_min("tomo_video"),
    script:
        "../scripts/tomo_video.py"
