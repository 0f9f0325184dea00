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
        zarr=directory(layout.volume()),
        tif=layout.volume_tif(),
        nrrd=layout.volume_nrrd(),
        json=layout.volume_json(),
        provenance=layout.provenance(layout.volume()),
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
        layout.log("tomo_volume/{specimen}/{recon}"),
    benchmark:
        layout.benchmark("tomo_volume/{specimen}/{recon}")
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
        tif=layout.volume_tif(recon="whole"),
    output:
        video=report(
            layout.slice_video(),
            caption="../report/slice_video.rst",
            category="2 Slices",
            subcategory="{specimen}",
        ),
        provenance=layout.provenance(layout.slice_video()),
    params:
        video=lambda wc: PARAMS[wc.specimen]["video"],
        code=code_digest("video", script="tomo_video"),
    log:
        layout.log("tomo_video/{specimen}"),
    benchmark:
        layout.benchmark("tomo_video/{specimen}")
    threads: 1
    resources:
        mem_mb=mem_mb("tomo_video"),
        runtime=runtime_min("tomo_video"),
    script:
        "../scripts/tomo_video.py"
