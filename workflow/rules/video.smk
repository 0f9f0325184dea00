# Videos to leaf through a stack: the registered slices (level-equalised, resized) and,
# on request (`video: raw: true`), the raw photos.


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
        code=code_digest("video", script="slice_video"),
    log:
        f"{RES}/logs/slice_video/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/slice_video/{{specimen}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("video"),
        runtime=runtime_min("video"),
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
        provenance=f"{RES}/{{specimen}}/video/raw.provenance.json",
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        video=lambda wc: PARAMS[wc.specimen]["video"],
        code=code_digest("video", script="slice_video"),
    log:
        f"{RES}/logs/raw_video/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/raw_video/{{specimen}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("video"),
        runtime=runtime_min("video"),
    script:
        "../scripts/slice_video.py"
