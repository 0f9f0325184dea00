"""Rule `assemble`: place the parts of an assembly and merge their meshes."""

from pathlib import Path

from grindstack.assemble import assemble_parts
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run

with rule_run(snakemake, "assemble") as log:
    out, p, inp = snakemake.output, snakemake.params, snakemake.input
    parts = []
    for i, part in enumerate(p.parts):
        parts.append(
            {
                "name": part["name"],
                "mesh_ply": Path(inp[f"mesh{i}"]),
                "slices_dir": Path(inp[f"slices{i}"]),
                "transforms_tsv": Path(inp[f"transforms{i}"]),
                "pixel_size_um": part["pixel_size_um"],
                "slice_spacing_um": part["slice_spacing_um"],
                "placement": part["placement"],
                "colour": part["colour"],
                "channel": part["channel"],
                "volume_tif": Path(inp[f"volume{i}"]) if f"volume{i}" in inp.keys() else None,
                "threshold_json": Path(inp[f"threshold{i}"]) if f"threshold{i}" in inp.keys() else None,
            }
        )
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
    joined = [str(part["volume_tif"]) for part in parts if part["volume_tif"] is not None]
    joined += [str(part["threshold_json"]) for part in parts if part["threshold_json"] is not None]
    write_provenance(
        Path(out.provenance),
        inputs=[inp[f"mesh{i}"] for i in range(len(parts))] + [inp[f"transforms{i}"] for i in range(len(parts))]
        + joined,
        params={"parts": p.parts, "gap_mm": p.gap_mm, "icp_refine": p.icp_refine, "mesh": p.mesh, "code": p.code},
        outputs=[out.glb, out.ply, out.stl, out.placement],
    )
