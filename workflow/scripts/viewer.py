"""Rules `objects`, `viewer_page` and `assembly_viewer_page`: the coloured objects of a
specimen (objects.glb) and the self-contained viewer pages."""

from pathlib import Path

from grindstack.params import ViewerParams
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.viewer import (
    assembly_viewer,
    photo_layer,
    specimen_viewer,
    volume_layer,
    write_specimen_objects,
)

with rule_run(snakemake, snakemake.rule) as log:
    inp, out, p = snakemake.input, snakemake.output, snakemake.params
    if snakemake.rule == "objects":
        meshes = dict(zip(p.recons, inp.meshes, strict=True))
        result = write_specimen_objects(meshes, Path(out.glb), specimen=snakemake.wildcards.specimen,
                                        colours=p.colours)
        inputs, outputs, params = list(inp.meshes), [out.glb], {"colours": p.colours, "code": p.code}
    elif snakemake.rule == "viewer_page":
        sp, v = snakemake.wildcards.specimen, ViewerParams.from_dict(p.viewer)
        if "volume" in inp.keys():  # a tomographic input: its volume's slices, windowed
            layer = volume_layer(Path(inp.volume), name=sp, volume_json=Path(inp.volume_json),
                                 max_px=v.slice_max_px, quality=v.jpeg_quality)
            slices_record = [inp.volume, inp.volume_json]
        else:
            layer = photo_layer(Path(inp.slices), Path(inp.transforms), name=sp,
                                pixel_size_um=p.units["pixel_size_um"], slice_spacing_um=p.units["slice_spacing_um"],
                                max_px=v.slice_max_px, quality=v.jpeg_quality)
            slices_record = [inp.transforms]
        result = specimen_viewer(Path(inp.glb), layer, Path(out.html), specimen=sp, max_faces=v.max_faces,
                                 orbit_faces=v.orbit_faces, log=log)
        inputs, outputs = [inp.glb, *slices_record], [out.html]
        params = {"viewer": p.viewer, "units": p.units, "assets": p.assets, "code": p.code}
    else:
        v = ViewerParams.from_dict(p.viewer)
        result = assembly_viewer(Path(inp.glb), Path(inp.placement), p.runs, Path(out.html),
                                 assembly=snakemake.wildcards.assembly, log=log, max_faces=v.max_faces,
                                 orbit_faces=v.orbit_faces, slice_max_px=v.slice_max_px,
                                 jpeg_quality=v.jpeg_quality)
        inputs, outputs = [inp.glb, inp.placement], [out.html]
        params = {"viewer": p.viewer, "runs": p.runs, "assets": p.assets, "code": p.code}
    log.info("%s: %s", snakemake.rule, result)
    write_provenance(Path(out.provenance), inputs=inputs, params=params, outputs=outputs, extra={"result": result})
