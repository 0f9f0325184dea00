"""Rule `register`: the continuity over all slabs, the registration checks and gate,
crop.json, registered/slices (hard links to the slabs' PNGs) and the provenance
(registration phase 5)."""

import json
from pathlib import Path

from grindstack import layout
from grindstack.io import discover_slices
from grindstack.params import DiscoveryParams, QcParams, RegisterParams
from grindstack.provenance import write_provenance
from grindstack.register import register_finish
from grindstack.rulekit import rule_run


def _paths(named) -> list[Path]:
    """A named input as a list of paths (one file or several)."""
    return [Path(named)] if isinstance(named, str) else [Path(p) for p in named]


with rule_run(snakemake, "register") as log:
    inp, out = snakemake.input, snakemake.output
    disc = DiscoveryParams.from_dict(snakemake.params.discovery)
    slices = discover_slices(Path(snakemake.params.raw_dir), order=disc.order, allow_gaps=disc.allow_gaps)
    plan = json.loads(Path(inp.plan).read_text(encoding="utf-8"))
    register_finish(
        slices,
        plan,
        _paths(inp.warps),
        params=RegisterParams.from_dict(snakemake.params.register),
        slices_dir=Path(out.slices),
        crop_json=Path(out.crop),
        transforms_tsv=Path(inp.transforms),
        drift_png=Path(inp.drift),
        residual_png=Path(inp.residual),
        slab_dirs=_paths(inp.slabs),
        qc_strict=QcParams.from_dict(snakemake.params.qc).strict,
        qc_failed_dir=Path(snakemake.params.qc_failed_dir),
        specimen=snakemake.wildcards.specimen,
        log=log,
    )
    crop = json.loads(Path(out.crop).read_text())
    corrections = Path(inp.corrections[0]) if inp.corrections else None
    write_provenance(
        Path(out.provenance),
        inputs=[s.path for s in slices] + ([corrections] if corrections else []),
        params={"discovery": snakemake.params.discovery, "register": snakemake.params.register, "raw_digest": snakemake.params.raw_digest,
                "code": snakemake.params.code, "qc": snakemake.params.qc,
                "method_used": crop["method"], "method_choice": crop["method_choice"]},
        # the datum document first: `--forcerun` of it (what `python -m grindstack verify` prints when a
        # photo changed) reruns every registration job that read the photos, and what follows
        outputs=[layout.registration_datum(snakemake.wildcards.specimen), inp.transforms, out.crop],
    )
