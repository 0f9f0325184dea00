"""Rule `assembly_xray`: virtual X-ray of an assembly's placed parts, framed like its turntable."""

import json
from pathlib import Path

from grindstack.params import XrayParams
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.xray import xray_assembly_video

with rule_run(snakemake, "assembly_xray") as log:
    inp, out, p = snakemake.input, snakemake.output, snakemake.params
    n = len(p.part_names)
    volumes = [Path(inp[f"volume{i}"]) for i in range(n)]  # OME-Zarr folders
    volume_jsons = [Path(inp[f"volume_json{i}"]) for i in range(n)]  # their average-down
    # the thresholds are inputs in fossil mode only (mean and max show the whole grey volume)
    thresholds = [Path(inp[f"threshold{i}"]) if f"threshold{i}" in inp.keys() else None for i in range(n)]
    # the placed meshes in the assembly's order, as the assembly turntable takes them
    meshes = [Path(part["placed_ply"]) for part in json.loads(Path(inp.placement).read_text())["parts"]]
    result = xray_assembly_video(
        Path(inp.placement),
        volumes,
        thresholds,
        meshes,
        Path(out.video),
        Path(out.poster),
        XrayParams.from_dict(p.xray),
        part_names=p.part_names,
        keep_radius_vox=p.keep_radius_vox,
        threads=snakemake.threads,
        volume_jsons=volume_jsons,
        log=log,
    )
    write_provenance(
        Path(out.provenance),
        inputs=[inp.placement, *volumes, *volume_jsons, *[t for t in thresholds if t is not None], *meshes],
        params={**p.xray, "part_names": p.part_names, "keep_radius_vox": p.keep_radius_vox, "code": p.code},
        outputs=[out.video, out.poster],
        extra={"result": result},
    )
