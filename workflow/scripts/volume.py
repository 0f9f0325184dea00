"""Rule `volume`: registered slices (+ retouch masks, dissection) -> calibrated volume."""

from pathlib import Path

from grindstack.io import image_info, registered_stack
from grindstack.params import VolumeParams
from grindstack.provenance import write_provenance
from grindstack.retouch import find_masks
from grindstack.rulekit import rule_run
from grindstack.volume import build_volume

with rule_run(snakemake, "volume") as log:
    out, p = snakemake.output, snakemake.params
    paths, names, dropped = registered_stack(Path(snakemake.input.slices), Path(snakemake.input.transforms))
    info = image_info(paths[0])
    hw = (info.height, info.width)
    # Masks are checked (names, sizes, readability) before any work is done.
    masks = find_masks(Path(p.mask_dir), names, hw, log=log)
    dissection = dict(p.dissection) if p.dissection else None
    if dissection and dissection.get("mask_dir"):
        dissection["masks"] = find_masks(Path(dissection["mask_dir"]), names, hw, log=log)
    build_volume(
        paths,
        Path(out.tif),
        Path(out.nrrd),
        Path(out.json),
        VolumeParams.from_dict(p.volume),
        pixel_size_um=p.units["pixel_size_um"],
        slice_spacing_um=p.units["slice_spacing_um"],
        dropped_positions=dropped,
        masks=masks,
        dissection=dissection,
        log=log,
    )
    write_provenance(
        Path(out.provenance),
        inputs=[snakemake.input.transforms, *snakemake.input.masks],
        params={"volume": p.volume, "units": p.units, "dissection": p.dissection, "code": p.code},
        outputs=[out.tif, out.nrrd, out.json],
        extra={"slices": [str(x) for x in paths]},
    )
