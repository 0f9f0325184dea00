"""Rule `simulate`: make a simulated grinding run (photos + truth).

The config entry is passed as it is: `seed`, `n_slices`, `height`, `width`, `pixel_size_um`,
`slice_spacing_um`, `split`, `image_format` and `scenario` (see grindstack.simulate.simulate_run).
"""

from pathlib import Path

from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.simulate import simulate_run

with rule_run(snakemake, "simulate") as log:
    simulate_run(Path(snakemake.output.run), log=log, **snakemake.params.cfg)
    write_provenance(
        Path(snakemake.output.provenance),
        inputs=[],
        params={"simulate": snakemake.params.cfg, "code": snakemake.params.code},
        outputs=[snakemake.output.run],
    )
