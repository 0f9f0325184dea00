# Videos to leaf through a stack: the registered slices (level-equalised, resized) and,
# on request (`video: raw: true`), the raw photos.


rule slice_video:
    """Level-equalised video of the registered slices, to leaf through the stack."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        slices=rules.register.output.slices,
        transforms=rules.register_plan.output.transforms,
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
        code=code_digest("video", script="slice_video"),
    log:
        layout.log("slice_video/{specimen}"),
    benchmark:
        layout.benchmark("slice_video/{specimen}")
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
        video=layout.raw_video(),
        provenance=layout.provenance(layout.raw_video()),
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        video=lambda wc: PARAMS[wc.specimen]["video"],
        code=code_digest("video", script="slice_video"),
    log:
        layout.log("raw_video/{specimen}"),
    benchmark:
        layout.benchmark("raw_video/{specimen}")
    threads: 1
    resources:
        mem_mb=mem_mb("video"),
        runtime=runtime_min("video"),
    script:
        "../scripts/slice_video.py"
