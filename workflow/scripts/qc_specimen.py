"""Rule `qc_specimen`: gather one specimen's plausibility checks into qc.json."""

from pathlib import Path

from grindstack.io import write_json
from grindstack.qc import specimen_summary, suggest_summary
from grindstack.rulekit import rule_run

with rule_run(snakemake, "qc_specimen") as log:
    inp = snakemake.input
    stages = {"registration": Path(inp.crop), "threshold": Path(inp.threshold)}
    for recon, stats in zip(snakemake.params.recons, inp.stats, strict=True):
        stages[f"mesh {recon}"] = Path(stats)
    # no drift plot for a tomographic input (not registered)
    figures = {k: Path(getattr(inp, k)) for k in ("drift", "histogram", "contact", "poster") if getattr(inp, k)}
    if inp.suggest:  # suggested retouching, once asked for (`snakemake suggest`)
        figures["suggest"] = Path(inp.suggest[1])
    summary = specimen_summary(snakemake.wildcards.specimen, stages, figures)
    if inp.suggest:
        summary["suggest"] = suggest_summary(Path(inp.suggest[0]))
    write_json(Path(snakemake.output.json), summary)
    log.info("%s: QC %s", snakemake.wildcards.specimen, summary["level"])
