"""Rule `register_warp`: pass 2 of the registration for one slab: each photo warped into the
crop and written into the slab's folder (phase 4)."""

import json
from pathlib import Path

from grindstack.io import discover_slices
from grindstack.params import DiscoveryParams
from grindstack.register import register_warp, save_warp
from grindstack.rulekit import rule_run

with rule_run(snakemake, "register_warp") as log:
    disc = DiscoveryParams.from_dict(snakemake.params.discovery)
    slices = discover_slices(Path(snakemake.params.raw_dir), order=disc.order, allow_gaps=disc.allow_gaps)
    plan = json.loads(Path(snakemake.input.plan).read_text(encoding="utf-8"))
    start, stop = snakemake.params.positions
    doc = register_warp(slices, range(start, stop), plan, Path(snakemake.output.slab), threads=snakemake.threads, log=log)
    save_warp(Path(snakemake.output.warp), doc)
