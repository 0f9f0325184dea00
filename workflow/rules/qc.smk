# Quality control: every stage's plausibility checks gathered per specimen (qc.json) and on
# one page for the whole run (results/qc.html, also in `snakemake --report`).


rule qc_specimen:
    """One specimen's checks from every stage (registration, threshold, each mesh), with the
    figures to look at."""
    input:
        # a tomographic input is not registered: its volume record stands in
        crop=lambda wc: f"{RES}/{wc.specimen}/" + ("volume/whole.json" if wc.specimen in TOMO else "registered/crop.json"),
        threshold=f"{RES}/{{specimen}}/threshold/threshold.json",
        stats=lambda wc: [f"{RES}/{wc.specimen}/mesh/{r}_stats.json" for r in P.recons(wc.specimen)],
        drift=lambda wc: [] if wc.specimen in TOMO else f"{RES}/{wc.specimen}/registered/drift.png",
        histogram=f"{RES}/{{specimen}}/threshold/histogram.png",
        contact=f"{RES}/{{specimen}}/threshold/contact_sheet.png",
        poster=f"{RES}/{{specimen}}/render/whole_poster.png",
        # segment.method trained: the training record and the volume's pixels near probability 0.5
        segment=lambda wc: P.segment_model(wc.specimen)[1:],
        volume_json=lambda wc: [f"{RES}/{wc.specimen}/volume/whole.json"] if P.segment_model(wc.specimen) else [],
        suggest=suggest_outputs,
    output:
        json=f"{RES}/{{specimen}}/qc.json",
    params:
        recons=lambda wc: P.recons(wc.specimen),
        code=code_digest("qc", script="qc_specimen"),
    log:
        f"{RES}/logs/qc/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/qc/{{specimen}}.tsv"
    threads: 1
    resources:
        mem_mb=300,
        runtime=5,
    script:
        "../scripts/qc_specimen.py"


rule qc_report:
    """The QC page of the whole run: a row of traffic lights per specimen and assembly."""
    input:
        specimens=lambda wc: [f"{RES}/{sp}/qc.json" for sp in SPECIMENS],
        placements=lambda wc: [f"{RES}/assemblies/{a}/placement.json" for a in config["assemblies"]],
    output:
        html=report(f"{RES}/qc.html", caption="../report/qc.rst", category="0 Quality control"),
    params:
        assemblies=list(config["assemblies"]),
        code=code_digest("qc", script="qc_report"),
    log:
        f"{RES}/logs/qc/report.log",
    benchmark:
        f"{RES}/benchmarks/qc/report.tsv"
    threads: 1
    resources:
        mem_mb=500,
        runtime=5,
    script:
        "../scripts/qc_report.py"
