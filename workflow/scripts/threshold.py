"""Rule `threshold`: choose the isosurface grey level; histogram and contact sheet."""

from pathlib import Path

from grindstack.params import QcParams, ThresholdParams
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.volume import choose_threshold

with rule_run(snakemake, "threshold") as log:
    t = snakemake.params.threshold
    choose_threshold(
        Path(snakemake.input.zarr),
        Path(snakemake.output.json),
        Path(snakemake.output.histogram),
        Path(snakemake.output.contact),
        ThresholdParams.from_dict(t),
        qc_strict=QcParams.from_dict(snakemake.params.qc).strict,
        qc_failed_dir=Path(snakemake.params.qc_failed_dir),
        specimen=snakemake.wildcards.specimen,
        log=log,
    )
    out = snakemake.output
    write_provenance(
        Path(out.provenance),
        inputs=[snakemake.input.zarr],
        params={"threshold": t, "qc": snakemake.params.qc, "code": snakemake.params.code},
        outputs=[out.json, out.histogram, out.contact],
    )
