# Retouch masks are user data in retouch/<specimen>/ (read by the volume rule, never
# written). This stage makes paint-ready templates under results/ to paint them on.


rule retouch_templates:
    """Registered slices with the threshold overlay, at the exact registered size, to paint
    retouch masks on (with retouch.interpolate, also the masks' outlines: solid on key slices,
    dashed where interpolated). Written to results/, never into retouch/."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        slices=rules.register.output.slices,
        transforms=rules.register_plan.output.transforms,
        threshold=rules.threshold.output.json,
        # with retouch.interpolate the templates outline the masks (dashed where interpolated)
        masks=lambda wc: P.mask_inputs(wc.specimen, "whole") if P.interpolates(wc.specimen) else [],
    output:
        templates=directory(layout.retouch_templates()),
        provenance=layout.provenance(layout.retouch_templates()),
    params:
        volume=lambda wc: PARAMS[wc.specimen]["volume"],
        mask_dir=lambda wc: str(P.mask_dir(wc.specimen)),
        interpolate=lambda wc: P.interpolates(wc.specimen),
        objects=lambda wc: P.objects(wc.specimen),  # a trained specimen's objects: their strokes outlined too
        code=code_digest("retouch", script="retouch_templates"),
    log:
        layout.log("retouch_templates/{specimen}"),
    benchmark:
        layout.benchmark("retouch_templates/{specimen}")
    threads: 1
    resources:
        mem_mb=mem_mb("templates"),
        runtime=runtime_min("templates"),
    script:
        "../scripts/retouch_templates.py"


rule templates:
    """Target: paint-ready templates for every specimen (`snakemake --cores 2 templates`)."""
    localrule: True
    input:
        expand(layout.retouch_templates(), specimen=[sp for sp in SPECIMENS if sp not in TOMO]),
