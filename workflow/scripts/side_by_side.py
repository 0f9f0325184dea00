"""Rules `side_by_side` and `assembly_side_by_side`: turntable | X-ray in one video."""

from pathlib import Path

from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.video import side_by_side_video

with rule_run(snakemake, snakemake.rule) as log:
    inp, out, p = snakemake.input, snakemake.output, snakemake.params
    result = side_by_side_video(Path(inp.turntable), Path(inp.xray), Path(out.video), fps=p.fps, log=log)
    write_provenance(
        Path(out.provenance),
        inputs=[inp.turntable, inp.xray],
        params={"fps": p.fps, "code": p.code},
        outputs=[out.video],
        extra={"result": result},
    )
