"""Rules `slice_video` (registered slices) and `raw_video` (raw photos)."""

from pathlib import Path

from grindstack.io import discover_slices, registered_stack
from grindstack.params import DiscoveryParams, VideoParams
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.video import make_slice_video

with rule_run(snakemake, snakemake.rule) as log:
    v = VideoParams.from_dict(snakemake.params.video)
    if snakemake.rule == "raw_video":
        d = DiscoveryParams.from_dict(snakemake.params.discovery)
        paths = list(discover_slices(Path(snakemake.params.raw_dir), order=d.order, allow_gaps=d.allow_gaps))
    else:
        paths, _, _ = registered_stack(Path(snakemake.input.slices), Path(snakemake.input.transforms))
    make_slice_video(paths, Path(snakemake.output.video), fps=v.fps, max_width=v.max_width, log=log)
    raw = snakemake.rule == "raw_video"
    write_provenance(
        Path(snakemake.output.provenance),
        inputs=sorted({s.path for s in paths}) if raw else [snakemake.input.transforms],
        params={"video": snakemake.params.video, "code": snakemake.params.code} | ({"raw_digest": snakemake.params.raw_digest} if raw else {}),
        outputs=[snakemake.output.video],
    )
