"""Rules `turntable` (one reconstruction's mesh) and `assembly_turntable` (an assembly's
placed parts, each in its colour): a Cycles turntable."""

import json
from pathlib import Path

from grindstack.params import RenderParams
from grindstack.provenance import write_provenance
from grindstack.render import render_turntable
from grindstack.rulekit import rule_run

with rule_run(snakemake, snakemake.rule) as log:
    out, p = snakemake.output, snakemake.params
    if snakemake.rule == "assembly_turntable":
        placement = json.loads(Path(snakemake.input.placement).read_text())
        meshes = [Path(part["placed_ply"]) for part in placement["parts"]]  # in the assembly's order
        colours = [part.get("colour") for part in placement["parts"]]
    else:
        meshes, colours = [Path(x) for x in snakemake.input], p.colours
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
        params={"render": p.render, "colours": colours, "code": p.code},
        outputs=[out.video, out.poster, out.blend],
        extra={"result": result},
    )
