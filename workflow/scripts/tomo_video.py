"""Rule `tomo_video`: the slices of a tomographic volume through its display window."""

from pathlib import Path

from grindstack.io import read_volume_display, read_volume_tiff
from grindstack.params import VideoParams
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.video import make_volume_video

with rule_run(snakemake, "tomo_video") as log:
    v = VideoParams.from_dict(snakemake.params.video)
    vol, _ = read_volume_tiff(Path(snakemake.input.tif))
    window, _ = read_volume_display(Path(snakemake.input.tif))
    make_volume_video(vol, Path(snakemake.output.video), window=window, fps=v.fps, max_width=v.max_width,
                      log=log)
    write_provenance(
        Path(snakemake.output.provenance),
        inputs=[snakemake.input.tif],
        params={"video": snakemake.params.video, "window": list(window), "code": snakemake.params.code},
        outputs=[snakemake.output.video],
    )
