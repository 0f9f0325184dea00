# Registration to the datum (fiducial edges / intensity / manual corrections) and crop, in
# five phases (grindstack.register): register_datum (per specimen) -> register_fit (per slab:
# pass 1) -> register_plan (per specimen: chains, corrections, crop, table, plots) ->
# register_warp (per slab: pass 2, the slab's PNGs) -> register (per specimen: continuity,
# checks, crop.json, registered/slices as hard links to the slabs' PNGs). The results are
# those of grindstack.register.specimen.register_specimen, byte for byte, whatever the slab size.

REGISTERED = f"{RES}/{{specimen}}/registered"


rule register_datum:
    """Registration, phase 1: the settings and corrections checked, the photos checked, the
    method chosen (auto), the datum photo's fiducial edges fitted."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        raw=raw_inputs,
        corrections=corrections_input,
    output:
        datum=f"{REGISTERED}/plan/datum.json",
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        # names, sizes and mtime_ns of the photos: a photo replaced by an older copy reruns too
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        code=code_digest("register", script="register_datum"),
    log:
        f"{RES}/logs/register_datum/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/register_datum/{{specimen}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("register_datum"),
        runtime=runtime_min("register_datum"),
    script:
        "../scripts/register_datum.py"


rule register_fit:
    """Registration, phase 2 (one job per slab): pass 1 for the slab's kept slices (fiducial
    fits with the intensity fallback, or the intensity pairs and keyframes)."""
    wildcard_constraints:
        specimen=PHOTO_RE,
        slab="[0-9]{4}",
    input:
        raw=raw_inputs,
        datum=f"{REGISTERED}/plan/datum.json",
    output:
        fit=f"{REGISTERED}/plan/fit_{{slab}}.npz",
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        positions=register_slab_positions,
        code=code_digest("register", script="register_fit"),
    log:
        f"{RES}/logs/register_fit/{{specimen}}/{{slab}}.log",
    benchmark:
        f"{RES}/benchmarks/register_fit/{{specimen}}/{{slab}}.tsv"
    threads: 2
    resources:
        mem_mb=mem_mb("register_fit"),
        runtime=runtime_min("register_fit"),
    script:
        "../scripts/register_fit.py"


rule register_plan:
    """Registration, phase 3 (reads no photo): every slice's transform (fallbacks and
    intensity runs chained, keyframe drift corrected), the corrections, the crop, the
    transforms table and the drift and residual plots."""
    wildcard_constraints:
        specimen=PHOTO_RE,
    input:
        datum=f"{REGISTERED}/plan/datum.json",
        fits=slab_fit_files,
    output:
        plan=f"{REGISTERED}/plan/plan.json",
        transforms=f"{REGISTERED}/transforms.tsv",
        drift=report(
            f"{REGISTERED}/drift.png",
            caption="../report/drift.rst",
            category="1 Registration",
            subcategory="{specimen}",
        ),
        residual=report(
            f"{REGISTERED}/residual.png",
            caption="../report/residual.rst",
            category="1 Registration",
            subcategory="{specimen}",
        ),
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        qc_failed_dir=lambda wc: f"{RES}/{wc.specimen}/qc/failed/register",
        code=code_digest("register", script="register_plan"),
    log:
        f"{RES}/logs/register_plan/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/register_plan/{{specimen}}.tsv"
    threads: 2
    resources:
        mem_mb=mem_mb("register_plan"),
        runtime=runtime_min("register_plan"),
    script:
        "../scripts/register_plan.py"


rule register_warp:
    """Registration, phase 4 (one job per slab): pass 2 for the slab's kept slices, each photo
    warped into the crop and written as a lossless PNG into the slab's folder."""
    wildcard_constraints:
        specimen=PHOTO_RE,
        slab="[0-9]{4}",
    input:
        raw=raw_inputs,
        plan=f"{REGISTERED}/plan/plan.json",
    output:
        slab=directory(f"{REGISTERED}/slabs/{{slab}}"),
        warp=f"{REGISTERED}/plan/warp_{{slab}}.npz",
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        positions=register_slab_positions,
        code=code_digest("register", script="register_warp"),
    log:
        f"{RES}/logs/register_warp/{{specimen}}/{{slab}}.log",
    benchmark:
        f"{RES}/benchmarks/register_warp/{{specimen}}/{{slab}}.tsv"
    threads: 2
    resources:
        mem_mb=mem_mb("register_warp"),
        runtime=runtime_min("register_warp"),
    script:
        "../scripts/register_warp.py"


rule register:
    """Registration, phase 5: the continuity over all slabs, the registration checks and
    their gate, crop.json, and registered/slices (hard links to the slabs' PNGs)."""
    wildcard_constraints:
        specimen=PHOTO_RE,  # tomographic inputs: tomo.smk
    input:
        raw=raw_inputs,
        corrections=corrections_input,
        plan=f"{REGISTERED}/plan/plan.json",
        warps=slab_warp_files,
        slabs=slab_dirs,
        transforms=f"{REGISTERED}/transforms.tsv",
        drift=f"{REGISTERED}/drift.png",
        residual=f"{REGISTERED}/residual.png",
    output:
        slices=directory(f"{REGISTERED}/slices"),
        crop=f"{REGISTERED}/crop.json",
        provenance=f"{REGISTERED}/transforms.provenance.json",
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        qc=config["qc"],
        qc_failed_dir=lambda wc: f"{RES}/{wc.specimen}/qc/failed/register",
        code=code_digest("register", script="register"),
    log:
        f"{RES}/logs/register/{{specimen}}.log",
    benchmark:
        f"{RES}/benchmarks/register/{{specimen}}.tsv"
    threads: 1
    resources:
        mem_mb=mem_mb("register"),
        runtime=runtime_min("register"),
    script:
        "../scripts/register.py"
