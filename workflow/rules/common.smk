# Wiring only: the validated project (grindstack.project.Project: config, sheet, raw inputs,
# sizes and resource models, part lists, targets), wildcard constraints and the input
# functions of the rules.
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(workflow.basedir) / "src"))

from grindstack import layout  # noqa: E402
from grindstack.io import InputError  # noqa: E402
from grindstack.project import Project  # noqa: E402
from grindstack.provenance import code_digest, data_digest  # noqa: E402
from grindstack.params import SuggestParams  # noqa: E402
from grindstack.qc import end_of_run  # noqa: E402

try:
    P = Project.load(config, Path(workflow.basedir) / "workflow" / "schemas")
except InputError as e:
    # a one-line error naming the file/row and the fix, before any job runs
    sys.stderr.write(f"grindstack: {e}\n")
    raise SystemExit(1)

SPECIMENS = P.specimens
PARAMS = P.params
SUGGEST_PARAMS = SuggestParams().as_dict()  # suggest.smk: how suggestions are found
# Tomographic inputs (DICOM series, NIfTI, NRRD, signed/float TIFF) are read once into the
# volume by the tomo_volume rule (tomo.smk); the photo rules never see them.
TOMO = P.tomo
PHOTO_RE = "|".join(re.escape(sp) for sp in SPECIMENS if sp not in TOMO) or "^$"
TOMO_RE = "|".join(map(re.escape, TOMO)) or "^$"
# A photo stack that fits one slab registers in one job (register_single), a longer one slab
# by slab in five phases (register_datum, register_fit, register_plan, register_warp, register).
ONE_JOB_RE = "|".join(re.escape(sp) for sp in SPECIMENS if sp not in TOMO and P.registers_in_one_job(sp)) or "^$"
SLABBED_RE = "|".join(re.escape(sp) for sp in SPECIMENS if sp not in TOMO and not P.registers_in_one_job(sp)) or "^$"


wildcard_constraints:
    specimen="|".join(map(re.escape, SPECIMENS)) if SPECIMENS else "^$",
    recon="|".join(sorted({re.escape(r) for sp in SPECIMENS for r in P.recons(sp)})) or "^$",
    sim="|".join(map(re.escape, config["simulate"])) or "^$",
    assembly="|".join(map(re.escape, config["assemblies"])) or "^$",
    slab="[0-9]{4}",


def raw_inputs(wc):
    return P.raw_inputs(wc.specimen)


def raw_folder(wc):
    """The registration's input: the photos' folder (its photos are in raw_digest)."""
    return P.raw_folder(wc.specimen)


def corrections_input(wc):
    return P.corrections_input(wc.specimen)


def mask_inputs(wc):
    return P.mask_inputs(wc.specimen, wc.recon)


def slab_mask_inputs(wc):
    """The masks of one volume slab's slices: a mask edit reruns that slab only."""
    return P.slab_mask_inputs(wc.specimen, wc.recon, wc.slab)


def slab_fit_files(wc):
    return P.slab_outputs(wc.specimen, layout.slab_fit)


def slab_warp_files(wc):
    return P.slab_outputs(wc.specimen, layout.slab_warp)


def slab_dirs(wc):
    return P.slab_outputs(wc.specimen, layout.registered_slab)


def volume_slab_registered(wc):
    """The registered slices a volume slab reads: of a stack registered slab by slab, the slab
    folders it needs (Project.volume_slab_sources), so it runs soon after they are warped, while
    they are in the page cache; of one registered in one job, registered/slices."""
    if P.registers_in_one_job(wc.specimen):
        return [layout.registered_slices(wc.specimen)]
    return [layout.registered_slab(wc.specimen, slab=s) for s in P.volume_slab_sources(wc.specimen, wc.slab)]


def registration_slab_size(wc):
    """Photos per registration slab (its folders hold the slices), or 0: registered in one job."""
    return 0 if P.registers_in_one_job(wc.specimen) else P.slab_size(wc.specimen)


def warp_priority(wc):
    """register_warp's priority (below volume_slab's 10000): the slabs every volume slab reads
    (Project.modality_slabs) and their partners (volume slabs go in pairs) first, then the
    others in stack order, so that the two warps of a pair follow each other."""
    first = {f"{int(s) ^ k:04d}" for s in P.modality_slabs(wc.specimen) for k in (0, 1)}
    return 5000 if wc.slab in first else 4999 - int(wc.slab)


def volume_slab_stores(wc):
    return P.slab_outputs(wc.specimen, layout.volume_slab, recon=wc.recon)


def register_slab_positions(wc):
    """The slab's photo positions [a, b) (dropped slices included), as a params value."""
    pos = P.slab_positions(wc.specimen, wc.slab)
    return [pos.start, pos.stop]


def xray_inputs(wc):
    return P.xray_inputs(wc.specimen, wc.recon)


def assembly_part_inputs(wc):
    return P.assembly_part_inputs(wc.assembly)


def assembly_xray_inputs(wc):
    return P.assembly_xray_inputs(wc.assembly)


def mem_mb(rule_name, key="specimen"):
    """The `resources: mem_mb` of a rule, from the model in Project.mem_mb (a slab job's from its slab)."""
    return lambda wc: P.mem_mb(rule_name, getattr(wc, key), getattr(wc, "slab", None))


def runtime_min(rule_name, key="specimen"):
    """The `resources: runtime` (minutes) of a rule, from the model in Project.runtime_min."""
    return lambda wc: P.runtime_min(rule_name, getattr(wc, key), getattr(wc, "slab", None))


def print_run_summary(log, failed):
    """End of a run: whether it failed and where, then each specimen's QC warnings and errors."""
    sys.stderr.write(end_of_run(Path(layout.RES), SPECIMENS, failed=failed, snakemake_logs=log or []))


def suggest_outputs(wc):
    """The specimen's suggested retouching (suggest.smk) once it has been asked for (its
    suggest.json exists): then the QC report shows it and keeps it up to date."""
    made = Path(layout.suggest_json(wc.specimen))
    return [str(made), layout.suggest_sheet(wc.specimen)] if made.exists() and wc.specimen not in TOMO else []
