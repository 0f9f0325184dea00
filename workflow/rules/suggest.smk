# Suggested retouching (issue #27): paint layers for review under results/, never in retouch/.


rule suggest_retouch:
    """Suggested retouch masks of one specimen from its volume before masks and its
    threshold: red over stray grains and ghosts, green over halo losses (RGBA PNGs in the
    retouch colours, transparent elsewhere), with their counts and a thumbnail sheet."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        slices=f"{RES}/{{specimen}}/registered/slices",
        transforms=f"{RES}/{{specimen}}/registered/transforms.tsv",
        threshold=f"{RES}/{{specimen}}/threshold/threshold.json",
    output:
        masks=directory(f"{RES}/{{specimen}}/suggest"),
        json=f"{RES}/{{specimen}}/suggest.json",
        sheet=f"{RES}/{{specimen}}/suggest.png",
    params:
        volume=lambda wc: PARAMS[wc.specimen]["volume"],
        suggest=SUGGEST_PARAMS,
        code=code_digest("suggest", script="suggest"),
    log:
        f"{RES}/logs/suggest/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/suggest/{{specimen}}.tsv"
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
        expand(f"{RES}/{{specimen}}/suggest.json", specimen=[sp for sp in SPECIMENS if sp not in TOMO]),
