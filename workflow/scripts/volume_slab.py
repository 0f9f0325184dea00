"""Rule `volume_slab`: registered slices (+ retouch masks, dissection) -> one slab of the volume."""

from pathlib import Path

from grindstack.io import image_info, registered_stack
from grindstack.params import VolumeParams
from grindstack.provenance import write_provenance
from grindstack.retouch import check_object_colours, find_masks
from grindstack.rulekit import rule_run
from grindstack.volume import build_volume_slab, resampling_maps

with rule_run(snakemake, "volume_slab") as log:
    p = snakemake.params
    volume = VolumeParams.from_dict(p.volume)
    # the whole stack (every slab job settles the modality from the same slices, and a dropped
    # slice at the slab's edge is filled from the next slab's first kept slice)
    # (of a stack registered slab by slab, from the slab folders: the inputs, made already, checked)
    made = [snakemake.input.slices] if isinstance(snakemake.input.slices, str) else list(snakemake.input.slices)
    paths, names, dropped = registered_stack(
        Path(made[0]), Path(snakemake.input.transforms), slab_dirs=p.slab_dirs if p.slab_size else None,
        slab_size=p.slab_size, present=made)
    info = image_info(paths[0])
    hw = (info.height, info.width)
    # Masks are checked before any work is done: every name, and the sizes and pixels of the
    # slab's own (its inputs: those of its slices and of the neighbours it fills dropped ones from).
    mine = [Path(m) for m in snakemake.input.masks]
    # a trained specimen's objects: their stroke colours are no unknown colours
    colours = check_object_colours(p.segment["objects"], p.mask_dir) if p.segment["method"] == "trained" else None
    masks = find_masks(Path(p.mask_dir), names, hw, log=log, only=mine, colours=colours)
    dissection = dict(p.dissection) if p.dissection else None
    if dissection and dissection.get("mask_dir"):
        dissection["masks"] = find_masks(Path(dissection["mask_dir"]), names, hw, log=log, only=mine)
    build_volume_slab(
        paths,
        tuple(p.positions),
        Path(snakemake.output.store),
        volume,
        pixel_size_um=p.units["pixel_size_um"],
        slice_spacing_um=p.units["slice_spacing_um"],
        dropped_positions=dropped,
        masks=masks,
        dissection=dissection,
        model=[Path(m) for m in snakemake.input.model],  # segment.method trained: probability planes
        threads=snakemake.threads,
        model_object=p.segment_object,  # an object of segment.objects: its class probability
        log=log,
        warps=(resampling_maps(Path(snakemake.input.transforms), Path(snakemake.input.plan))
               if volume.equalise_resampling else None),
        interpolate=bool(p.interpolate),
    )
    out = snakemake.output
    # the masks and corrections this slab was made from (verify names a mask whose pixels
    # changed under the same name and time); the product to remake is the slab store
    write_provenance(
        Path(out.provenance),
        inputs=[snakemake.input.transforms, snakemake.input.plan, *mine, *snakemake.input.model],
        params={"positions": p.positions, "volume": p.volume, "units": p.units, "dissection": p.dissection,
                "interpolate": bool(p.interpolate), "segment": p.segment, "segment_object": p.segment_object,
                "code": p.code},
        outputs=[Path(out.store) / ".zattrs"],
        extra={"product": str(out.store)},
    )
