"""Rule `register_single`: a stack that fits one slab registered in one job, the five phases
in one process (grindstack.register.register_specimen): the same products, byte for byte, as
the phase jobs (register_datum ... register) make of a longer stack."""

import json
from pathlib import Path

from grindstack.io import check_slices, discover_slices
from grindstack.params import DiscoveryParams, QcParams, RegisterParams
from grindstack.provenance import write_provenance
from grindstack.register import register_specimen
from grindstack.rulekit import rule_run

with rule_run(snakemake, "register_single") as log:
    inp, out, par = snakemake.input, snakemake.output, snakemake.params
    disc = DiscoveryParams.from_dict(par.discovery)
    slices = discover_slices(Path(par.raw_dir), order=disc.order, allow_gaps=disc.allow_gaps, log=log)
    info = check_slices(slices, log=log)
    log.info("%d slices of %dx%d px, %d channel(s), %s", len(slices), info.width, info.height, info.channels, info.dtype)
    corrections = Path(inp.corrections[0]) if inp.corrections else None
    register_specimen(
        slices,
        Path(out.slices),
        params=RegisterParams.from_dict(par.register),
        transforms_tsv=Path(out.transforms),
        crop_json=Path(out.crop),
        drift_png=Path(out.drift),
        residual_png=Path(out.residual),
        corrections_tsv=corrections,
        threads=snakemake.threads,
        qc_strict=QcParams.from_dict(par.qc).strict,
        qc_failed_dir=Path(par.qc_failed_dir),
        specimen=snakemake.wildcards.specimen,
        datum_json=Path(out.datum),
        plan_json=Path(out.plan),
        log=log,
    )
    crop = json.loads(Path(out.crop).read_text(encoding="utf-8"))
    # the record of rule `register`'s, with this rule's code digest
    write_provenance(
        Path(out.provenance),
        inputs=[s.path for s in slices] + ([corrections] if corrections else []),
        params={"discovery": par.discovery, "register": par.register, "raw_digest": par.raw_digest,
                "code": par.code, "qc": par.qc, "method_used": crop["method"], "method_choice": crop["method_choice"]},
        outputs=[out.datum, out.transforms, out.crop],
    )
