# Registration to the datum (fiducial edges / intensity / manual corrections) and crop.


rule register:
    """Register every slice of a specimen to the datum and crop all slices identically."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        raw=raw_inputs,
        corrections=corrections_input,
    output:
        slices=directory(f"{RES}/{{specimen}}/registered/slices"),
        transforms=f"{RES}/{{specimen}}/registered/transforms.tsv",
        crop=f"{RES}/{{specimen}}/registered/crop.json",
        drift=report(
            f"{RES}/{{specimen}}/registered/drift.png",
            caption="../report/drift.rst",
            category="1 Registration",
            subcategory="{specimen}",
        ),
        residual=report(
            f"{RES}/{{specimen}}/registered/residual.png",
            caption="../report/residual.rst",
            category="1 Registration",
            subcategory="{specimen}",
        ),
        provenance=f"{RES}/{{specimen}}/registered/transforms.provenance.json",
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        # names, sizes and mtime_ns of the photos: a photo replaced by an older copy reruns too
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        qc=config["qc"],
        qc_failed_dir=lambda wc: f"{RES}/{wc.specimen}/qc/failed/register",
        code=code_digest("register"),
    log:
        f"{RES}/logs/register/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/register/{{specimen}}.tsv"
    threads: 2
    resources:
        mem_mb=mem_mb("register"),
        runtime=runtime_min("register"),
    script:
        "../scripts/register.py"
