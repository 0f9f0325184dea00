"""Rule `suggest_retouch`: suggested retouch masks (red: grains, ghosts; green: halo losses)."""

from pathlib import Path

from grindstack.imaging import read_threshold, resolve_modality
from grindstack.io import read_image, registered_stack, write_json
from grindstack.params import VolumeParams
from grindstack.rulekit import rule_run
from grindstack.suggest import SuggestParams, grey_stack, suggest, suggestion_sheet, write_suggestions

with rule_run(snakemake, "suggest_retouch") as log:
    paths, _, _ = registered_stack(Path(snakemake.input.slices), Path(snakemake.input.transforms))
    v = VolumeParams.from_dict(snakemake.params.volume)
    invert, flatten, _ = resolve_modality([read_image(paths[0]), read_image(paths[len(paths) // 2])],
                                          v.invert, v.flatten_sigma_px)
    vol = grey_stack(paths, channel=v.channel, invert=invert, flatten_sigma_px=flatten)
    threshold = read_threshold(Path(snakemake.input.threshold))
    red, green = suggest(vol, threshold, SuggestParams.from_dict(snakemake.params.suggest))
    names = [p.stem for p in paths]
    counts = write_suggestions(names, red, green, Path(snakemake.output.masks))
    suggestion_sheet(vol, red, green, names, counts, Path(snakemake.output.sheet))
    write_json(Path(snakemake.output.json), {"threshold": threshold, **counts,
                                            "sheet": Path(snakemake.output.sheet).name})
    log.info("suggest: %d slices with suggestions, %d px red, %d px green", len(counts["slices"]),
             counts["red_px"], counts["green_px"])
