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
        raw_digest=lambda wc: raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        qc=config["qc"],
        qc_failed_dir=lambda wc: f"{RES}/{wc.specimen}/qc/failed/register",
        code=code_digest("register", "io", "geometry", "qc"),
    log:
        f"{RES}/logs/register/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/register/{{specimen}}.tsv"
    threads: 2
    resources:
        mem_mb=lambda wc: int(500 + 30 * slice_mb(wc.specimen) * 4),
        runtime=lambda wc: 5 + n_slices(wc.specimen) // 60,
    script:
        "../scripts/register.py"


rule slice_video:
    """Level-equalised video of the registered slices, to leaf through the stack."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        slices=f"{RES}/{{specimen}}/registered/slices",
        transforms=f"{RES}/{{specimen}}/registered/transforms.tsv",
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
        code=code_digest("video", "io"),
    log:
        f"{RES}/logs/slice_video/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/slice_video/{{specimen}}.tsv"
    threads: 1
    resources:
        mem_mb=lambda wc: int(400 + 10 * slice_mb(wc.specimen)),
        runtime=lambda wc: 5 + n_slices(wc.specimen) // 100,
    script:
        "../scripts/slice_video.py"


rule raw_video:
    """Video of the raw photos (for checking the registration); `video: raw: true`."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        raw=raw_inputs,
    output:
        video=f"{RES}/{{specimen}}/video/raw.mp4",
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        video=lambda wc: PARAMS[wc.specimen]["video"],
        code=code_digest("video", "io"),
    log:
        f"{RES}/logs/raw_video/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/raw_video/{{specimen}}.tsv"
    threads: 1
    resources:
        mem_mb=lambda wc: int(400 + 10 * slice_mb(wc.specimen)),
        runtime=lambda wc: 5 + n_slices(wc.specimen) // 100,
    script:
        "../scripts/slice_video.py"
