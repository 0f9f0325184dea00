"""Rule `qc_report`: the run's QC page (results/qc.html)."""

import json
from pathlib import Path

from grindstack.qc import assembly_summary, write_report
from grindstack.rulekit import rule_run

with rule_run(snakemake, "qc_report") as log:
    summaries = [json.loads(Path(p).read_text()) for p in snakemake.input.specimens]
    for name, placement in zip(snakemake.params.assemblies, snakemake.input.placements, strict=True):
        summaries.append(assembly_summary(name, Path(placement)))
    write_report(summaries, Path(snakemake.output.html))
    log.info("QC report of %d specimens/assemblies: %s", len(summaries),
             ", ".join(f"{s['specimen']} {s['level']}" for s in summaries))
