"""Rules `objects`, `viewer_page` and `assembly_viewer_page`: the coloured objects of a
specimen (objects.glb) and the self-contained viewer pages."""

from pathlib import Path

from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.viewer import assembly_viewer, specimen_viewer, write_specimen_objects

with rule_run(snakemake, snakemake.rule) as log:
    inp, out, p = snakemake.input, snakemake.output, snakemake.params
    if snakemake.rule == "objects":
        meshes = dict(zip(p.recons, inp.meshes, strict=True))
        result = write_specimen_objects(meshes, Path(out.glb), specimen=snakemake.wildcards.specimen,
                                        colours=p.colours)
        inputs, outputs, params = list(inp.meshes), [out.glb], {"colours": p.colours, "code": p.code}
    elif snakemake.rule == "viewer_page":
        result = specimen_viewer(Path(inp.glb), Path(inp.slices), Path(inp.transforms), Path(out.html),
                                 specimen=snakemake.wildcards.specimen, log=log, **p.units, **p.viewer)
        inputs, outputs = [inp.glb, inp.transforms], [out.html]
        params = {"viewer": p.viewer, "units": p.units, "assets": p.assets, "code": p.code}
    else:
        result = assembly_viewer(Path(inp.glb), Path(inp.placement), p.runs, Path(out.html),
                                 assembly=snakemake.wildcards.assembly, log=log, **p.viewer)
        inputs, outputs = [inp.glb, inp.placement], [out.html]
        params = {"viewer": p.viewer, "runs": p.runs, "assets": p.assets, "code": p.code}
    log.info("%s: %s", snakemake.rule, result)
    write_provenance(Path(out.provenance), inputs=inputs, params=params, outputs=outputs, extra={"result": result})
