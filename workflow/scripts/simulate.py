"""Rule `simulate`: make a simulated grinding run (photos + truth)."""

from pathlib import Path

from grindstack.rulekit import rule_run
from grindstack.simulate import simulate_run

with rule_run(snakemake, "simulate") as log:
    simulate_run(Path(snakemake.output[0]), log=log, **snakemake.params.cfg)
