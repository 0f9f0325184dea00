"""Rule `retouch_templates`: paint-ready templates of the registered slices."""

from pathlib import Path

from grindstack.io import registered_stack
from grindstack.provenance import write_provenance
from grindstack.retouch import write_templates
from grindstack.rulekit import rule_run

with rule_run(snakemake, "retouch_templates") as log:
    paths, _, _ = registered_stack(Path(snakemake.input.slices), Path(snakemake.input.transforms))
    v = snakemake.params.volume
    write_templates(
        paths,
        Path(snakemake.input.threshold),
        Path(snakemake.output.templates),
        channel=v["channel"],
        invert=v["invert"],
        flatten_sigma_px=v["flatten_sigma_px"],
        log=log,
    )
    write_provenance(
        Path(snakemake.output.provenance),
        inputs=[snakemake.input.transforms, snakemake.input.threshold],
        params={"volume": v, "code": snakemake.params.code},
        outputs=[snakemake.output.templates],
    )
