"""Rule `register_fit`: pass 1 of the registration for one slab of slices (phase 2)."""

import json
from pathlib import Path

from grindstack.io import discover_slices
from grindstack.params import DiscoveryParams, RegisterParams
from grindstack.register import register_fit, save_fit
from grindstack.rulekit import rule_run

with rule_run(snakemake, "register_fit") as log:
    disc = DiscoveryParams.from_dict(snakemake.params.discovery)
    slices = discover_slices(Path(snakemake.params.raw_dir), order=disc.order, allow_gaps=disc.allow_gaps)
    datum = json.loads(Path(snakemake.input.datum).read_text(encoding="utf-8"))
    start, stop = snakemake.params.positions
    doc = register_fit(slices, range(start, stop), datum, params=RegisterParams.from_dict(snakemake.params.register),
                       threads=snakemake.threads, log=log)
    save_fit(Path(snakemake.output.fit), doc)
