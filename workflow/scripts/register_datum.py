"""Rule `register_datum`: discover and check the photos, read the corrections, choose the
method, fit the datum photo's fiducial edges (registration phase 1)."""

from pathlib import Path

from grindstack.io import check_slices, discover_slices, write_json
from grindstack.params import DiscoveryParams, RegisterParams
from grindstack.register import register_datum
from grindstack.rulekit import rule_run

with rule_run(snakemake, "register_datum") as log:
    disc = DiscoveryParams.from_dict(snakemake.params.discovery)
    slices = discover_slices(Path(snakemake.params.raw_dir), order=disc.order, allow_gaps=disc.allow_gaps, log=log)
    info = check_slices(slices, log=log)
    log.info("%d slices of %dx%d px, %d channel(s), %s", len(slices), info.width, info.height, info.channels, info.dtype)
    corrections = Path(snakemake.input.corrections[0]) if snakemake.input.corrections else None
    doc = register_datum(slices, params=RegisterParams.from_dict(snakemake.params.register),
                         corrections_tsv=corrections, threads=snakemake.threads, log=log)
    write_json(Path(snakemake.output.datum), doc)
