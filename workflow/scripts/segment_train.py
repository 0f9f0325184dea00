"""Rule `segment_train`: registered slices + retouch strokes -> the classifier and its record."""

from pathlib import Path

from grindstack.io import image_info, registered_stack
from grindstack.params import SegmentParams
from grindstack.retouch import check_object_colours, find_masks
from grindstack.rulekit import rule_run
from grindstack.segment import train_from_strokes

with rule_run(snakemake, "segment_train") as log:
    p = snakemake.params
    paths, names, _ = registered_stack(Path(snakemake.input.slices), Path(snakemake.input.transforms))
    info = image_info(paths[0])
    colours = check_object_colours(p.segment["objects"], p.mask_dir)  # segment.objects: no unknown colours
    masks = find_masks(Path(p.mask_dir), names, (info.height, info.width), log=log, colours=colours)
    train_from_strokes(paths, masks, SegmentParams.from_dict(p.segment), Path(snakemake.output.model),
                       Path(snakemake.output.json), where=p.mask_dir, specimen=snakemake.wildcards.specimen,
                       threads=snakemake.threads, log=log)
