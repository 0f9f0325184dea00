"""Rule `assembly_xray`: virtual X-ray of an assembly's placed parts, framed like its turntable."""

from pathlib import Path

from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.xray import xray_assembly_video

with rule_run(snakemake, "assembly_xray") as log:
    inp, out, p = snakemake.input, snakemake.output, snakemake.params
    n = len(p.part_names)
    volumes = [Path(inp[f"volume{i}"]) for i in range(n)]
    thresholds = [Path(inp[f"threshold{i}"]) for i in range(n)]
    # the placed meshes, as the assembly turntable reads them (parts/NN_<name>.ply)
    meshes = sorted(Path(inp.parts).glob("*.ply"))
    result = xray_assembly_video(
        Path(inp.placement),
        volumes,
        thresholds,
        meshes,
        Path(out.video),
        Path(out.poster),
        part_names=p.part_names,
        keep_radius_vox=p.keep_radius_vox,
        threads=snakemake.threads,
        log=log,
        **p.xray,
    )
    write_provenance(
        Path(out.provenance),
        inputs=[inp.placement, *volumes, *thresholds, *meshes],
        params={**p.xray, "part_names": p.part_names, "keep_radius_vox": p.keep_radius_vox, "code": p.code},
        outputs=[out.video, out.poster],
        extra={"result": result},
    )
