"""Rule `tomo_volume`: a DICOM series, NIfTI, NRRD or signed/float TIFF -> calibrated volume."""

from pathlib import Path

from grindstack.params import TomographyParams, VolumeParams
from grindstack.provenance import write_provenance
from grindstack.rulekit import rule_run
from grindstack.tomo_volume import build_tomo_volume

with rule_run(snakemake, "tomo_volume") as log:
    out, p = snakemake.output, snakemake.params
    v = VolumeParams.from_dict(p.volume)
    summary = build_tomo_volume(
        Path(p.raw_dir),
        Path(out.tif),
        Path(out.nrrd),
        Path(out.json),
        slice_spacing_um=p.units["slice_spacing_um"],
        pixel_size_um=p.units["pixel_size_um"],
        invert=v.invert,
        flatten_sigma_px=v.flatten_sigma_px,
        register_method=p.register_method,
        xy_factor=v.xy_factor,
        z_factor=v.z_factor,
        window=p.window,
        dissection=dict(p.dissection) if p.dissection else None,
        log=log,
        out_zarr=Path(out.zarr),
        tomography=TomographyParams.from_dict(p.tomography).as_dict(),
    )
    write_provenance(
        Path(out.provenance),
        inputs=list(snakemake.input.raw),
        params={"volume": p.volume, "units": p.units, "register_method": p.register_method, "window": p.window,
                "dissection": p.dissection, "raw_digest": p.raw_digest, "code": p.code, "tomography": p.tomography,
                "spacing_um_zyx": summary["spacing_um_zyx"], "spacing_source": summary["spacing_source"],
                "reading": summary["reading"]},
        outputs=[Path(out.zarr) / ".zattrs", out.tif, out.nrrd, out.json],
    )
