"""Rule `xray`: mean-intensity projection video of a volume."""

from pathlib import Path

from grindstack.provenance import write_provenance
from grindstack.render import xray_video
from grindstack.rulekit import rule_run

with rule_run(snakemake, "xray") as log:
    out, p = snakemake.output, snakemake.params
    kw = {k: getattr(p, k) for k in ("frames", "fps", "mode", "axis", "elevation_deg", "direction", "max_size")}
    result = xray_video(Path(snakemake.input.tif), Path(out.video), Path(out.poster), threads=snakemake.threads, log=log, **kw)
    write_provenance(
        Path(out.provenance),
        inputs=[snakemake.input.tif],
        params={**kw, "code": p.code},
        outputs=[out.video, out.poster],
        extra={"result": result},
    )
