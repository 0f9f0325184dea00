"""Rules `turntable` and `assembly_turntable`: Cycles turntable of one or more meshes."""

from pathlib import Path

from grindstack.params import RenderParams
from grindstack.provenance import write_provenance
from grindstack.render import render_turntable
from grindstack.rulekit import rule_run

with rule_run(snakemake, snakemake.rule) as log:
    out, p = snakemake.output, snakemake.params
    meshes = [Path(x) for x in snakemake.input]
    result = render_turntable(
        meshes,
        Path(out.video),
        Path(out.poster),
        Path(out.blend),
        RenderParams.from_dict(p.render),
        part_colours=p.colours,
        threads=snakemake.threads,
        log=log,
    )
    write_provenance(
        Path(out.provenance),
        inputs=meshes,
        params={"render": p.render, "colours": p.colours, "code": p.code},
        outputs=[out.video, out.poster, out.blend],
        extra={"result": result},
    )
