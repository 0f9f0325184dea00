"""Rule `mesh`: volume + threshold -> cleaned, smoothed, decimated mesh in mm."""

from pathlib import Path

from grindstack.mesh import mesh_specimen
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run

with rule_run(snakemake, "mesh") as log:
    out, p = snakemake.output, snakemake.params
    stats = mesh_specimen(
        Path(snakemake.input.tif),
        Path(snakemake.input.threshold),
        out_ply=Path(out.ply),
        out_stl=Path(out.stl),
        out_obj=Path(out.obj),
        out_glb=Path(out.glb),
        stats_json=Path(out.stats),
        threads=snakemake.threads,
        log=log,
        **p.mesh,
    )
    write_provenance(
        Path(out.provenance),
        inputs=[snakemake.input.tif, snakemake.input.threshold],
        params={"mesh": p.mesh, "code": p.code},
        outputs=[out.ply, out.stl, out.obj, out.glb, out.stats],
    )
