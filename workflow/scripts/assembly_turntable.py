"""Rule `assembly_turntable`: Cycles turntable of an assembly's placed parts."""

import json
from pathlib import Path

from grindstack.params import RenderParams
from grindstack.provenance import write_provenance
from grindstack.render import render_turntable
from grindstack.rulekit import rule_run

with rule_run(snakemake, "assembly_turntable") as log:
    out, p = snakemake.output, snakemake.params
    placement = json.loads(Path(snakemake.input.placement).read_text())
    meshes = sorted(Path(snakemake.input.parts).glob("*.ply"))
    colours = [part.get("colour") for part in placement["parts"]]
    result = render_turntable(
        meshes,
        Path(out.video),
        Path(out.poster),
        Path(out.blend),
        RenderParams.from_dict(p.render),
        part_colours=colours,
        threads=snakemake.threads,
        log=log,
    )
    write_provenance(
        Path(out.provenance),
        inputs=meshes,
        params={"render": p.render, "code": p.code},
        outputs=[out.video, out.poster, out.blend],
        extra={"result": result},
    )
