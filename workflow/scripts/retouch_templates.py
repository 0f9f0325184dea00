"""Rule `retouch_templates`: paint-ready templates of the registered slices."""

from pathlib import Path

from grindstack.io import image_info, registered_stack
from grindstack.params import VolumeParams
from grindstack.provenance import write_provenance
from grindstack.retouch import KeyMasks, check_object_colours, find_masks, write_templates
from grindstack.rulekit import rule_run

with rule_run(snakemake, "retouch_templates") as log:
    p = snakemake.params
    paths, names, _ = registered_stack(Path(snakemake.input.slices), Path(snakemake.input.transforms))
    keys = None
    # a trained specimen's objects: their strokes are outlined too (and are no unknown colours)
    colours = check_object_colours(p.objects, p.mask_dir) if p.objects else None
    if p.interpolate:  # the masks' outlines, interpolated between the key slices
        info = image_info(paths[0])
        hw = (info.height, info.width)
        kept = {q.stem for q in paths}
        masks = {n: m for n, m in find_masks(Path(p.mask_dir), names, hw, log=log, colours=colours).items()
                 if n in kept}
        keys = KeyMasks(masks, {n: i for i, n in enumerate(names) if n in kept}, hw, interpolate=True, log=log)
    v = VolumeParams.from_dict(p.volume)
    write_templates(
        paths,
        Path(snakemake.input.threshold),
        Path(snakemake.output.templates),
        channel=v.channel,
        invert=v.invert,
        flatten_sigma_px=v.flatten_sigma_px,
        log=log,
        keys=keys,
        colours=colours,
    )
    write_provenance(
        Path(snakemake.output.provenance),
        inputs=[snakemake.input.transforms, snakemake.input.threshold, *snakemake.input.masks],
        params={"volume": p.volume, "interpolate": bool(p.interpolate), "objects": p.objects,
                "code": p.code},
        outputs=[snakemake.output.templates],
        extra={"product": str(snakemake.output.templates)},  # verify's --forcerun: the directory() output
    )
