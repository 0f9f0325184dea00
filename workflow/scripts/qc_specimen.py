"""Rule `qc_specimen`: gather one specimen's plausibility checks into qc.json."""

import json
from pathlib import Path

from grindstack.io import write_json
from grindstack.qc import paint_next_check, specimen_summary, suggest_summary
from grindstack.rulekit import rule_run

with rule_run(snakemake, "qc_specimen") as log:
    inp = snakemake.input
    stages = {"registration": Path(inp.crop), "threshold": Path(inp.threshold)}
    for recon, stats in zip(snakemake.params.recons, inp.stats, strict=True):
        stages[f"mesh {recon}"] = Path(stats)
    # no drift plot for a tomographic input (not registered)
    figures = {k: Path(getattr(inp, k)) for k in ("drift", "histogram", "contact", "poster") if getattr(inp, k)}
    extra = {}
    if inp.segment:  # segment.method trained: the training's checks and the slices to paint next
        stages["segment"] = Path(inp.segment[0])
        uncertain = json.loads(Path(inp.volume_json[0]).read_text()).get("uncertain_pixels", {})
        extra["segment"] = [paint_next_check(uncertain).to_dict()]
    if inp.suggest:  # suggested retouching, once asked for (`snakemake suggest`)
        figures["suggest"] = Path(inp.suggest[1])
    summary = specimen_summary(snakemake.wildcards.specimen, stages, figures, extra)
    if inp.suggest:
        summary["suggest"] = suggest_summary(Path(inp.suggest[0]))
    write_json(Path(snakemake.output.json), summary)
    log.info("%s: QC %s", snakemake.wildcards.specimen, summary["level"])
