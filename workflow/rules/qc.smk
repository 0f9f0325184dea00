# Quality control: every stage's plausibility checks gathered per specimen (qc.json) and on
# one page for the whole run (results/qc.html, also in `snakemake --report`).


rule qc_specimen:
    """One specimen's checks from every stage (registration, threshold, each mesh), with the
    figures to look at."""
    input:
        # a tomographic input is not registered: its volume record stands in
        crop=lambda wc: layout.volume_json(wc.specimen, "whole") if wc.specimen in TOMO else layout.crop(wc.specimen),
        threshold=layout.threshold(),
        stats=lambda wc: [layout.mesh_stats(wc.specimen, r) for r in P.recons(wc.specimen)],
        drift=lambda wc: [] if wc.specimen in TOMO else layout.drift_plot(wc.specimen),
        histogram=layout.histogram(),
        contact=layout.contact_sheet(),
        poster=layout.poster(recon="whole"),
        # segment.method trained: the training record and the volume's pixels near probability 0.5
        segment=lambda wc: P.segment_model(wc.specimen)[1:],
        volume_json=lambda wc: [layout.volume_json(wc.specimen, "whole")] if P.segment_model(wc.specimen) else [],
        suggest=suggest_outputs,
    output:
        json=layout.specimen_qc(),
    params:
        recons=lambda wc: P.recons(wc.specimen),
        code=code_digest("qc", script="qc_specimen"),
    log:
        layout.log("qc/{specimen}"),
    benchmark:
        layout.benchmark("qc/{specimen}")
    threads: 1
    resources:
        mem_mb=300,
        runtime=5,
    script:
        "../scripts/qc_specimen.py"


rule qc_report:
    """The QC page of the whole run: a row of traffic lights per specimen and assembly."""
    input:
        specimens=lambda wc: [layout.specimen_qc(sp) for sp in SPECIMENS],
        placements=lambda wc: [layout.placement(a) for a in config["assemblies"]],
    output:
        html=report(layout.qc_page(), caption="../report/qc.rst", category="0 Quality control"),
    params:
        assemblies=list(config["assemblies"]),
        code=code_digest("qc", script="qc_report"),
    log:
        layout.log("qc/report"),
    benchmark:
        layout.benchmark("qc/report")
    threads: 1
    resources:
        mem_mb=500,
        runtime=5,
    script:
        "../scripts/qc_report.py"
