"""Rule `register_plan`: every slice's transform from the slabs' fits, the corrections, the
crop, the transforms table and the QC plots (registration phase 3; reads no photo)."""

import json
from pathlib import Path

from grindstack.io import discover_slices, write_json
from grindstack.params import DiscoveryParams, RegisterParams
from grindstack.register import register_plan
from grindstack.rulekit import rule_run

with rule_run(snakemake, "register_plan") as log:
    out = snakemake.output
    disc = DiscoveryParams.from_dict(snakemake.params.discovery)
    slices = discover_slices(Path(snakemake.params.raw_dir), order=disc.order, allow_gaps=disc.allow_gaps)
    datum = json.loads(Path(snakemake.input.datum).read_text(encoding="utf-8"))
    fits = snakemake.input.fits
    plan = register_plan(
        slices,
        datum,
        [Path(fits)] if isinstance(fits, str) else [Path(f) for f in fits],
        params=RegisterParams.from_dict(snakemake.params.register),
        transforms_tsv=Path(out.transforms),
        drift_png=Path(out.drift),
        residual_png=Path(out.residual),
        qc_failed_dir=Path(snakemake.params.qc_failed_dir),
        specimen=snakemake.wildcards.specimen,
        threads=snakemake.threads,
        log=log,
    )
    write_json(Path(out.plan), plan)
