"""Rule `simulate`: make a simulated grinding run (photos + truth).

The config entry is passed as it is: `seed`, `n_slices`, `height`, `width`, `pixel_size_um`,
`slice_spacing_um`, `split`, `image_format` and `scenario` (see grindstack.simulate.simulate_run).
"""

from pathlib import Path

from grindstack.params import SimulateParams
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.simulate import simulate_run

with rule_run(snakemake, "simulate") as log:
    s = SimulateParams.from_dict(snakemake.params.cfg)
    simulate_run(Path(snakemake.output.run), seed=s.seed, n_slices=s.n_slices, height=s.height, width=s.width,
                 pixel_size_um=s.pixel_size_um, slice_spacing_um=s.slice_spacing_um, split=s.split,
                 image_format=s.image_format, scenario=s.scenario, log=log)
    write_provenance(
        Path(snakemake.output.provenance),
        inputs=[],
        params={"simulate": snakemake.params.cfg, "code": snakemake.params.code},
        outputs=[snakemake.output.run],
    )
