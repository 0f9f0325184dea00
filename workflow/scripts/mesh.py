"""Rule `mesh`: volume + threshold -> cleaned, smoothed, decimated mesh in mm."""

from pathlib import Path

from grindstack.mesh import mesh_specimen
from grindstack.params import MeshParams, QcParams
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run

with rule_run(snakemake, "mesh") as log:
    out, p = snakemake.output, snakemake.params
    stats = mesh_specimen(
        Path(snakemake.input.vol),
        Path(snakemake.input.threshold),
        MeshParams.from_dict(p.mesh),
        volume_json=Path(snakemake.input.volume_json),
        out_ply=Path(out.ply),
        out_stl=Path(out.stl),
        out_obj=Path(out.obj),
        out_glb=Path(out.glb),
        stats_json=Path(out.stats),
        timing_json=Path(out.timing),
        removed_ply=Path(out.removed),
        pieces_dir=Path(out.pieces),
        contact_png=Path(snakemake.input.contact),
        qc_strict=QcParams.from_dict(p.qc).strict,
        qc_failed_dir=Path(p.qc_failed_dir),
        specimen=snakemake.wildcards.specimen,
        log=log,
    )
    write_provenance(
        Path(out.provenance),
        inputs=[snakemake.input.vol, snakemake.input.volume_json, snakemake.input.threshold],
        params={"mesh": p.mesh, "qc": p.qc, "code": p.code},
        outputs=[out.ply, out.stl, out.obj, out.glb, out.stats, out.removed],
    )
