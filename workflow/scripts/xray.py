"""Rule `xray`: virtual X-ray video of a volume, framed and turned like the turntable."""

from pathlib import Path

from grindstack.params import XrayParams
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.xray import xray_video

with rule_run(snakemake, "xray") as log:
    inp, out, p = snakemake.input, snakemake.output, snakemake.params
    fossil = "threshold" in inp.keys()  # fossil mode: the threshold and the mesh are inputs
    result = xray_video(
        Path(inp.vol),
        Path(out.video),
        Path(out.poster),
        XrayParams.from_dict(p.xray),
        threshold_json=Path(inp.threshold) if fossil else None,
        mesh_ply=Path(inp.mesh) if fossil else None,
        keep_radius_vox=p.keep_radius_vox,
        threads=snakemake.threads,
        volume_json=Path(inp.volume_json),
        log=log,
    )
    write_provenance(
        Path(out.provenance),
        inputs=list(inp),
        params={**p.xray, "keep_radius_vox": p.keep_radius_vox, "code": p.code},
        outputs=[out.video, out.poster],
        extra={"result": result},
    )
