# Suggested retouching (issue #27): paint layers for review under results/, never in retouch/.


rule suggest_retouch:
    """Suggested retouch masks of one specimen from its volume before masks and its
    threshold: red over stray grains and ghosts, green over halo losses (RGBA PNGs in the
    retouch colours, transparent elsewhere), with their counts and a thumbnail sheet."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        slices=rules.register.output.slices,
        transforms=rules.register_plan.output.transforms,
        threshold=rules.threshold.output.json,
    output:
        masks=directory(layout.suggested_masks()),
        json=layout.suggest_json(),
        sheet=layout.suggest_sheet(),
    params:
        volume=lambda wc: PARAMS[wc.specimen]["volume"],
        suggest=SUGGEST_PARAMS,
        code=code_digest("suggest", script="suggest"),
    log:
        layout.log("suggest/{specimen}"),
    benchmark:
        layout.benchmark("suggest/{specimen}")
    threads: 1
    resources:
        mem_mb=mem_mb("suggest"),
        runtime=runtime_min("suggest"),
    script:
        "../scripts/suggest.py"


rule suggest:
    """Target: suggested retouching for every photo specimen (`snakemake --cores 2 suggest`)."""
    localrule: True
    input:
        expand(layout.suggest_json(), specimen=[sp for sp in SPECIMENS if sp not in TOMO]),
