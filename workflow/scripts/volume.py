"""Rule `volume`: a reconstruction's volume slabs -> OME-Zarr, TIFF, NRRD and JSON summary."""

from pathlib import Path

from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.volume import gather_volume

with rule_run(snakemake, "volume") as log:
    out, p = snakemake.output, snakemake.params
    gather_volume([Path(s) for s in snakemake.input.slabs], Path(out.zarr), Path(out.tif), Path(out.nrrd),
                  Path(out.json), log=log)
    # the stores by their attrs (positions, settings, grey range, masks), not chunk by chunk
    write_provenance(
        Path(out.provenance),
        inputs=[Path(s) / ".zattrs" for s in snakemake.input.slabs],
        params={"volume": p.volume, "units": p.units, "dissection": p.dissection, "code": p.code},
        outputs=[Path(out.zarr) / ".zattrs", out.tif, out.nrrd, out.json],
    )
