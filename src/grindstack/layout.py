"""Where every product of the workflow lies: one function per output pattern, under the
results root :data:`RES` (``results/``, relative to the workflow folder).

The rule files (``workflow/rules/*.smk``), :class:`grindstack.project.Project` and the docs
take their paths from here, so an output's place is written once. Each function returns the
path string Snakemake needs; its arguments default to the rule's wildcards
(``layout.volume()`` is ``results/{specimen}/volume/{recon}.ome.zarr``,
``layout.volume("p", "whole")`` one volume's store). :func:`log` and :func:`benchmark` give
the jobs' log and benchmark files, :func:`provenance` the record beside a product.

Every product function is listed in :data:`PRODUCTS` with the rule that makes it and what it
holds: ``python -m grindstack.layout`` prints that table (``docs/products.md``, checked by
``tests/test_layout.py``).

Layer: foundations (imports nothing of the package).
"""

from __future__ import annotations

import sys
from collections.abc import Callable

__all__ = [
    "RES", "PRODUCTS", "log", "benchmark", "provenance", "qc_failed",
    "simulated", "registration_datum", "slab_fit", "registration_plan", "transforms", "drift_plot", "residual_plot",
    "registered_slab", "slab_warp", "registered_slices", "crop", "registration_provenance",
    "slice_video", "raw_video", "volume_slab", "segment_model", "segment_training", "volume", "volume_tif",
    "volume_nrrd", "volume_json", "threshold", "histogram", "contact_sheet", "retouch_templates",
    "suggested_masks", "suggest_json", "suggest_sheet", "mesh", "mesh_stats", "mesh_timing", "removed_pieces",
    "piece_thumbnails", "objects", "viewer_page", "turntable", "poster", "blend", "xray", "xray_poster",
    "side_by_side", "merged", "placement", "placed_parts", "assembly_turntable", "assembly_poster",
    "assembly_blend", "assembly_xray", "assembly_xray_poster", "assembly_side_by_side", "assembly_viewer_page",
    "specimen_qc", "qc_page", "products_table",
]

#: the results root, relative to the workflow folder
RES = "results"
SP, RECON, SLAB, SIM, ASM = "{specimen}", "{recon}", "{slab}", "{sim}", "{assembly}"

#: ``(pattern function, rule(s), what it holds)`` of every product, in the workflow's order
PRODUCTS: list[tuple[Callable[..., str], str, str]] = []
#: the arguments the table shows a product function with (``{fn name: kwargs}``)
_SHOWN: dict[str, dict] = {}


def _product(rule: str, holds: str, **shown):
    """Record a product function in :data:`PRODUCTS` (the docs' table shows it called with
    ``shown``, e.g. every format of a mesh)."""
    def register(fn):
        PRODUCTS.append((fn, rule, holds))
        _SHOWN[fn.__name__] = shown
        return fn
    return register


def _assembly_dir(asm: str) -> str:
    return f"{RES}/assemblies/{asm}"


def log(name: str) -> str:
    """A job's log file, ``results/logs/<name>.log`` (``name`` e.g. ``"mesh/{specimen}/{recon}"``)."""
    return f"{RES}/logs/{name}.log"


def benchmark(name: str) -> str:
    """A job's benchmark (Snakemake's TSV of time and memory), ``results/benchmarks/<name>.tsv``."""
    return f"{RES}/benchmarks/{name}.tsv"


def provenance(product: str) -> str:
    """The provenance record beside a product: its name without the extension (both of
    ``.ome.zarr``) + ``.provenance.json`` (``mesh/whole.ply`` -> ``mesh/whole.provenance.json``)."""
    folder, _, name = product.rpartition("/")
    stem = name.removesuffix(".ome.zarr") if name.endswith(".ome.zarr") else name.rsplit(".", 1)[0]
    return f"{folder}/{stem}.provenance.json"


def qc_failed(sp: str = SP, stage: str = "{stage}") -> str:
    """Where a stage that stopped on its gate keeps its figures and checks (``mesh_<recon>``
    for a mesh); not a rule output: removed when the stage succeeds again."""
    return f"{RES}/{sp}/qc/failed/{stage}"


# ---------------------------------------------------------------------- simulate


@_product("simulate", "simulated photos of a `simulate:` entry (`part/`, `counterpart/`) and their ground truth")
def simulated(sim: str = SIM) -> str:
    return f"{RES}/simulated/{sim}"


# ---------------------------------------------------------------------- register


@_product("register_datum, register_single", "the datum photo's fiducial edges, the method chosen, the settings checked")
def registration_datum(sp: str = SP) -> str:
    return f"{RES}/{sp}/registered/plan/datum.json"


@_product("register_fit", "pass 1 of one slab: the fits of its kept slices")
def slab_fit(sp: str = SP, slab: str = SLAB) -> str:
    return f"{RES}/{sp}/registered/plan/fit_{slab}.npz"


@_product("register_plan, register_single", "every slice's transform, the corrections and the crop")
def registration_plan(sp: str = SP) -> str:
    return f"{RES}/{sp}/registered/plan/plan.json"


@_product("register_plan, register_single", "per slice: dx_px, dy_px, angle_deg (photo -> datum), fit residual, method")
def transforms(sp: str = SP) -> str:
    return f"{RES}/{sp}/registered/transforms.tsv"


@_product("register_plan, register_single", "the registration's drift plot")
def drift_plot(sp: str = SP) -> str:
    return f"{RES}/{sp}/registered/drift.png"


@_product("register_plan, register_single", "the fit residual of every slice")
def residual_plot(sp: str = SP) -> str:
    return f"{RES}/{sp}/registered/residual.png"


@_product("register_warp", "one slab's registered, cropped slices (lossless PNG)")
def registered_slab(sp: str = SP, slab: str = SLAB) -> str:
    return f"{RES}/{sp}/registered/slabs/{slab}"


@_product("register_warp", "pass 2 of one slab: its warps")
def slab_warp(sp: str = SP, slab: str = SLAB) -> str:
    return f"{RES}/{sp}/registered/plan/warp_{slab}.npz"


@_product("register, register_single", "every registered slice (hard links to the slabs' PNGs)")
def registered_slices(sp: str = SP) -> str:
    return f"{RES}/{sp}/registered/slices"


@_product("register, register_single", "the common crop box and the registration checks")
def crop(sp: str = SP) -> str:
    return f"{RES}/{sp}/registered/crop.json"


@_product("register, register_single", "the registration's provenance: the photos' checksums, settings, versions")
def registration_provenance(sp: str = SP) -> str:
    return provenance(transforms(sp))


# ---------------------------------------------------------------------- videos


@_product("slice_video, tomo_video", "level-equalised video of the registered slices (a tomographic volume's slices)")
def slice_video(sp: str = SP) -> str:
    return f"{RES}/{sp}/video/slices.mp4"


@_product("raw_video", "video of the raw photos (`video: raw: true`)")
def raw_video(sp: str = SP) -> str:
    return f"{RES}/{sp}/video/raw.mp4"


# ---------------------------------------------------------------------- volume


@_product("volume_slab", "one slab of a reconstruction's grey volume (Zarr), retouched and averaged down")
def volume_slab(sp: str = SP, recon: str = RECON, slab: str = SLAB) -> str:
    return f"{RES}/{sp}/volume/slabs/{recon}/{slab}.zarr"


@_product("segment_train", "the trained fossil/matrix classifier (`segment.method: trained`)")
def segment_model(sp: str = SP) -> str:
    return f"{RES}/{sp}/segment/model.joblib"


@_product("segment_train", "the classifier's class counts, feature importances and leave-one-slice-out accuracy")
def segment_training(sp: str = SP) -> str:
    return f"{RES}/{sp}/segment/train.json"


@_product("volume, tomo_volume", "the grey volume as chunked multiscale OME-Zarr (what threshold, mesh, X-ray read)")
def volume(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/volume/{recon}.ome.zarr"


@_product("volume, tomo_volume", "the same voxels as TIFF (opens calibrated in Fiji, µm)")
def volume_tif(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/volume/{recon}.tif"


@_product("volume, tomo_volume", "the same voxels as NRRD (3D Slicer, mm)")
def volume_nrrd(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/volume/{recon}.nrrd"


@_product("volume, tomo_volume", "the volume's summary: shape, spacing, settings, masks, levels")
def volume_json(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/volume/{recon}.json"


@_product("threshold", "the isosurface grey level and its checks")
def threshold(sp: str = SP) -> str:
    return f"{RES}/{sp}/threshold/threshold.json"


@_product("threshold", "the volume's histogram with the threshold")
def histogram(sp: str = SP) -> str:
    return f"{RES}/{sp}/threshold/histogram.png"


@_product("threshold", "slices with the threshold's outline")
def contact_sheet(sp: str = SP) -> str:
    return f"{RES}/{sp}/threshold/contact_sheet.png"


# ---------------------------------------------------------------------- retouch, suggest


@_product("retouch_templates", "paint-ready templates of the registered slices (target `templates`)")
def retouch_templates(sp: str = SP) -> str:
    return f"{RES}/{sp}/retouch_templates"


@_product("suggest_retouch", "suggested retouch masks (RGBA PNG paint layers, target `suggest`)")
def suggested_masks(sp: str = SP) -> str:
    return f"{RES}/{sp}/suggest"


@_product("suggest_retouch", "the suggestions' counts per slice")
def suggest_json(sp: str = SP) -> str:
    return f"{RES}/{sp}/suggest.json"


@_product("suggest_retouch", "thumbnails of the suggestions")
def suggest_sheet(sp: str = SP) -> str:
    return f"{RES}/{sp}/suggest.png"


# ---------------------------------------------------------------------- mesh


@_product("mesh", "the isosurface in mm: cleaned, smoothed, decimated", fmt="{ply,stl,obj,glb}")
def mesh(sp: str = SP, recon: str = RECON, fmt: str = "ply") -> str:
    return f"{RES}/{sp}/mesh/{recon}.{fmt}"


@_product("mesh", "the mesh's stats: area, volume, watertight, components, bbox, decimation deviation, checks")
def mesh_stats(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/mesh/{recon}_stats.json"


@_product("mesh", "the seconds of each mesh step")
def mesh_timing(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/mesh/{recon}_timing.json"


@_product("mesh", "every island the clean-up removed, same frame (empty when none)")
def removed_pieces(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/mesh/{recon}_removed.ply"


@_product("mesh", "thumbnails of the pieces the island rule judged")
def piece_thumbnails(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/mesh/{recon}_pieces"


@_product("objects", "every reconstruction (whole, dissections, objects of segment.objects) as one named, "
          "coloured node (mm, the PLYs' frame)")
def objects(sp: str = SP) -> str:
    return f"{RES}/{sp}/mesh/objects.glb"


@_product("viewer_page", "the specimen's self-contained 3D viewer page")
def viewer_page(sp: str = SP) -> str:
    return f"{RES}/{sp}/viewer.html"


# ---------------------------------------------------------------------- renders


@_product("turntable", "Cycles turntable of a reconstruction")
def turntable(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/render/{recon}_turntable.mp4"


@_product("turntable", "the turntable's poster still")
def poster(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/render/{recon}_poster.png"


@_product("turntable", "the turntable's Blender scene")
def blend(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/render/{recon}.blend"


@_product("xray", "virtual X-ray turning like the turntable")
def xray(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/render/{recon}_xray.mp4"


@_product("xray", "the X-ray's poster still")
def xray_poster(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/render/{recon}_xray_poster.png"


@_product("side_by_side", "turntable | X-ray frame for frame (for talks)")
def side_by_side(sp: str = SP, recon: str = RECON) -> str:
    return f"{RES}/{sp}/render/{recon}_side_by_side.mp4"


# ---------------------------------------------------------------------- assemblies


@_product("assemble", "part and counterpart merged into one closed model", fmt="{glb,ply,stl}")
def merged(asm: str = ASM, fmt: str = "glb") -> str:
    return f"{_assembly_dir(asm)}/merged.{fmt}"


@_product("assemble", "every part's transform and the match quality")
def placement(asm: str = ASM) -> str:
    return f"{_assembly_dir(asm)}/placement.json"


@_product("assemble", "each part's mesh, placed")
def placed_parts(asm: str = ASM) -> str:
    return f"{_assembly_dir(asm)}/parts"


@_product("assembly_turntable", "the assembly's turntable, one colour per part")
def assembly_turntable(asm: str = ASM) -> str:
    return f"{_assembly_dir(asm)}/render/turntable.mp4"


@_product("assembly_turntable", "the assembly turntable's poster still")
def assembly_poster(asm: str = ASM) -> str:
    return f"{_assembly_dir(asm)}/render/poster.png"


@_product("assembly_turntable", "the assembly's Blender scene")
def assembly_blend(asm: str = ASM) -> str:
    return f"{_assembly_dir(asm)}/render/assembly.blend"


@_product("assembly_xray", "the assembly's virtual X-ray (every part placed as in placement.json)")
def assembly_xray(asm: str = ASM) -> str:
    return f"{_assembly_dir(asm)}/render/xray.mp4"


@_product("assembly_xray", "the assembly X-ray's poster still")
def assembly_xray_poster(asm: str = ASM) -> str:
    return f"{_assembly_dir(asm)}/render/xray_poster.png"


@_product("assembly_side_by_side", "the assembly's turntable | X-ray frame for frame")
def assembly_side_by_side(asm: str = ASM) -> str:
    return f"{_assembly_dir(asm)}/render/side_by_side.mp4"


@_product("assembly_viewer_page", "the assembly's 3D viewer page: one object per part, every part's slices")
def assembly_viewer_page(asm: str = ASM) -> str:
    return f"{_assembly_dir(asm)}/viewer.html"


# ---------------------------------------------------------------------- quality control


@_product("qc_specimen", "every stage's plausibility checks of one specimen")
def specimen_qc(sp: str = SP) -> str:
    return f"{RES}/{sp}/qc.json"


@_product("qc_report", "the run's QC page: traffic lights, the fixes, thumbnails")
def qc_page() -> str:
    return f"{RES}/qc.html"


# ---------------------------------------------------------------------- the docs' table


def products_table() -> str:
    """The Markdown table of every product (``docs/products.md``): pattern, rule, what it holds."""
    rows = []
    for fn, rule, holds in PRODUCTS:
        cell = holds.replace("|", "\\|")  # a '|' would end the table's cell
        rows.append(f"| `{fn(**_SHOWN[fn.__name__])}` | {rule} | {cell} |")
    return "\n".join([
        "# Products",
        "",
        "Every file and folder the workflow makes, from `grindstack.layout` (written by",
        "`python -m grindstack.layout > docs/products.md`; `tests/test_layout.py` fails when it is stale).",
        "`{specimen}` is a row of the sheet, `{recon}` `whole`, a dissection or an object of `segment.objects`",
        "(trained specimens), `{slab}` a slab (`0000`, ...), `{sim}` a `simulate:` entry, `{assembly}` an",
        "assembly. The main products have a",
        "`*.provenance.json` beside them (`layout.provenance`); logs are under `results/logs/`,",
        "benchmarks under `results/benchmarks/`, a stopped stage's evidence under",
        "`results/{specimen}/qc/failed/{stage}/`.",
        "",
        "| path | rule | what it holds |",
        "|---|---|---|",
        *rows,
        "",
    ])


if __name__ == "__main__":
    sys.stdout.write(products_table())
