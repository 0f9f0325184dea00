"""Rule `register`: discover and check the photos, register, crop, write QC plots."""

import json
from pathlib import Path

from grindstack.io import check_slices, discover_slices
from grindstack.params import RegisterParams
from grindstack.provenance import write_provenance
from grindstack.register import register_specimen
from grindstack.rulekit import rule_run

with rule_run(snakemake, "register") as log:
    out = snakemake.output
    disc = snakemake.params.discovery
    slices = discover_slices(Path(snakemake.params.raw_dir), order=disc["order"], allow_gaps=disc["allow_gaps"], log=log)
    info = check_slices(slices, log=log)
    log.info("%d slices of %dx%d px, %d channel(s), %s", len(slices), info.width, info.height, info.channels, info.dtype)
    corrections = Path(snakemake.input.corrections[0]) if snakemake.input.corrections else None
    checks = register_specimen(
        slices,
        Path(out.slices),
        params=RegisterParams.from_dict(snakemake.params.register),
        transforms_tsv=Path(out.transforms),
        crop_json=Path(out.crop),
        drift_png=Path(out.drift),
        residual_png=Path(out.residual),
        corrections_tsv=corrections,
        threads=snakemake.threads,
        qc_strict=snakemake.params.qc["strict"],
        qc_failed_dir=Path(snakemake.params.qc_failed_dir),
        specimen=snakemake.wildcards.specimen,
        log=log,
    )
    crop = json.loads(Path(out.crop).read_text())
    write_provenance(
        Path(out.provenance),
        inputs=[s.path for s in slices] + ([corrections] if corrections else []),
        params={"discovery": disc, "register": snakemake.params.register, "raw_digest": snakemake.params.raw_digest,
                "code": snakemake.params.code, "qc": snakemake.params.qc,
                "method_used": crop["method"], "method_choice": crop["method_choice"]},
        outputs=[out.transforms, out.crop],
    )
