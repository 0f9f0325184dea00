# Registration to the datum (fiducial edges / intensity / manual corrections) and crop, in
# five phases (grindstack.register): register_datum (per specimen) -> register_fit (per slab:
# pass 1) -> register_plan (per specimen: chains, corrections, crop, table, plots) ->
# register_warp (per slab: pass 2, the slab's PNGs) -> register (per specimen: continuity,
# checks, crop.json, registered/slices as hard links to the slabs' PNGs). The results are
# those of grindstack.register.specimen.register_specimen, byte for byte, whatever the slab size.
# A stack that fits one slab (Project.registers_in_one_job) runs those five phases in one job
# instead (register_single, at the end): the jobs' start-up would cost more than the slabs save.

rule register_datum:
    """Registration, phase 1: the settings and corrections checked, the photos checked, the
    method chosen (auto), the datum photo's fiducial edges fitted."""
    wildcard_constraints:
        specimen=SLABBED_RE,  # one slab: register_single; tomographic inputs: tomo.smk
    input:
        raw=raw_folder,  # the folder, not its photos: they are in raw_digest
        corrections=corrections_input,
    output:
        datum=layout.registration_datum(),
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        # names, sizes and mtime_ns of the photos: a photo replaced by an older copy reruns too
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        code=code_digest("register", script="register_datum"),
    log:
        layout.log("register_datum/{specimen}"),
    benchmark:
        layout.benchmark("register_datum/{specimen}")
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
        specimen=SLABBED_RE,
        slab="[0-9]{4}",
    input:
        # not the photos themselves (600 inputs to each of 12 slab jobs made the DAG of 50
        # specimens x 600 slices take minutes to build): a changed photo reruns register_datum
        # (its raw_digest, and the folder's time), whose document is this job's input
        datum=rules.register_datum.output.datum,
    output:
        fit=layout.slab_fit(),
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        positions=register_slab_positions,
        code=code_digest("register", script="register_fit"),
    log:
        layout.log("register_fit/{specimen}/{slab}"),
    benchmark:
        layout.benchmark("register_fit/{specimen}/{slab}")
    threads: 1  # one a core: a two-threaded fit used 1.1 cores; two one-core fits side by side finish sooner (bench/results.md)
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
        specimen=SLABBED_RE,
    input:
        datum=rules.register_datum.output.datum,
        fits=slab_fit_files,
    output:
        plan=layout.registration_plan(),
        transforms=layout.transforms(),
        drift=report(
            layout.drift_plot(),
            caption="../report/drift.rst",
            category="1 Registration",
            subcategory="{specimen}",
        ),
        residual=report(
            layout.residual_plot(),
            caption="../report/residual.rst",
            category="1 Registration",
            subcategory="{specimen}",
        ),
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        qc_failed_dir=lambda wc: layout.qc_failed(wc.specimen, "register"),
        code=code_digest("register", script="register_plan"),
    log:
        layout.log("register_plan/{specimen}"),
    benchmark:
        layout.benchmark("register_plan/{specimen}")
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
        specimen=SLABBED_RE,
        slab="[0-9]{4}",
    input:
        plan=rules.register_plan.output.plan,  # the photos: through register_datum (register_fit)
    output:
        slab=directory(layout.registered_slab()),
        warp=layout.slab_warp(),
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        positions=register_slab_positions,
        code=code_digest("register", script="register_warp"),
    log:
        layout.log("register_warp/{specimen}/{slab}"),
    benchmark:
        layout.benchmark("register_warp/{specimen}/{slab}")
    threads: 1  # one a core, so a warp runs beside a volume slab (a two-threaded warp used 1.5 cores)
    priority: warp_priority  # the slabs every volume slab reads (first and middle slices) first
    resources:
        mem_mb=mem_mb("register_warp"),
        runtime=runtime_min("register_warp"),
    script:
        "../scripts/register_warp.py"


rule register:
    """Registration, phase 5: the continuity over all slabs, the registration checks and
    their gate, crop.json, and registered/slices (hard links to the slabs' PNGs)."""
    wildcard_constraints:
        specimen=SLABBED_RE,  # one slab: register_single; tomographic inputs: tomo.smk
    input:
        corrections=corrections_input,
        plan=rules.register_plan.output.plan,  # the photos: through register_datum (register_fit)
        warps=slab_warp_files,
        slabs=slab_dirs,
        transforms=rules.register_plan.output.transforms,
        drift=rules.register_plan.output.drift,
        residual=rules.register_plan.output.residual,
    output:
        slices=directory(layout.registered_slices()),
        crop=layout.crop(),
        provenance=layout.registration_provenance(),
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        qc=config["qc"],
        qc_failed_dir=lambda wc: layout.qc_failed(wc.specimen, "register"),
        code=code_digest("register", script="register"),
    log:
        layout.log("register/{specimen}"),
    benchmark:
        layout.benchmark("register/{specimen}")
    threads: 1
    priority: 20000  # its checks gate the volume: run beside the last volume slabs, not after them
    resources:
        mem_mb=mem_mb("register"),
        runtime=runtime_min("register"),
    script:
        "../scripts/register.py"


rule register_single:
    """Registration of a stack that fits one slab, in one job: the five phases in one process
    (grindstack.register.register_specimen), the products of the phase jobs above, byte for
    byte (no per-slab documents: the registered slices are written into registered/slices)."""
    wildcard_constraints:
        specimen=ONE_JOB_RE,
    input:
        raw=raw_folder,  # the folder, not its photos: they are in raw_digest
        corrections=corrections_input,
    output:
        datum=layout.registration_datum(),
        plan=layout.registration_plan(),
        transforms=layout.transforms(),
        drift=report(
            layout.drift_plot(),
            caption="../report/drift.rst",
            category="1 Registration",
            subcategory="{specimen}",
        ),
        residual=report(
            layout.residual_plot(),
            caption="../report/residual.rst",
            category="1 Registration",
            subcategory="{specimen}",
        ),
        slices=directory(layout.registered_slices()),
        crop=layout.crop(),
        provenance=layout.registration_provenance(),
    params:
        raw_dir=lambda wc: SPECIMENS[wc.specimen]["raw_dir"],
        raw_digest=lambda wc: P.raw_digest(wc.specimen),
        discovery=lambda wc: PARAMS[wc.specimen]["discovery"],
        register=lambda wc: PARAMS[wc.specimen]["register"],
        qc=config["qc"],
        qc_failed_dir=lambda wc: layout.qc_failed(wc.specimen, "register"),
        code=code_digest("register", script="register_single"),
    log:
        layout.log("register_single/{specimen}"),
    benchmark:
        layout.benchmark("register_single/{specimen}")
    threads: 2
    resources:
        mem_mb=mem_mb("register_single"),
        runtime=runtime_min("register_single"),
    script:
        "../scripts/register_single.py"
