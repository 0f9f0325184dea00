"""Rule `assemble`: place the parts of an assembly and merge their meshes."""

from pathlib import Path

from grindstack.assemble import assemble_parts
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run

with rule_run(snakemake, "assemble") as log:
    out, p = snakemake.output, snakemake.params
    # the parts as grindstack.project.Project.assembly_parts lists them, with the files each is
    # made from (the same paths are the rule's declared inputs)
    files = ("mesh_ply", "slices_dir", "transforms_tsv", "volume_tif", "threshold_json")
    parts = [{k: Path(v) if k in files and v is not None else v for k, v in part.items()} for part in p.parts]
    result = assemble_parts(
        parts,
        out_glb=Path(out.glb),
        out_ply=Path(out.ply),
        out_stl=Path(out.stl),
        placement_json=Path(out.placement),
        parts_dir=Path(out.parts),
        gap_mm=p.gap_mm,
        icp_refine=p.icp_refine,
        mesh_params=dict(p.mesh),
        log=log,
    )
    write_provenance(
        Path(out.provenance),
        inputs=[part[k] for k in ("mesh_ply", "transforms_tsv") for part in parts]
        + [part[k] for k in ("volume_tif", "threshold_json") for part in parts if part[k] is not None],
        params={"parts": p.parts, "gap_mm": p.gap_mm, "icp_refine": p.icp_refine, "mesh": p.mesh, "code": p.code},
        outputs=[out.glb, out.ply, out.stl, out.placement],
    )
