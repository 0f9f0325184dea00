# grindstack: serial-grinding photographs -> registered stacks, volumes, meshes, assemblies
# and Blender Cycles turntables. One .smk per stage in workflow/rules/; the algorithms live
# in the grindstack package (src/grindstack/).
from snakemake.utils import min_version

min_version("9.0")


configfile: "config/config.yaml"


include: "workflow/rules/common.smk"
include: "workflow/rules/simulate.smk"
include: "workflow/rules/register.smk"
include: "workflow/rules/video.smk"
include: "workflow/rules/volume.smk"
include: "workflow/rules/tomo.smk"
include: "workflow/rules/retouch.smk"
include: "workflow/rules/suggest.smk"
include: "workflow/rules/mesh.smk"
include: "workflow/rules/assemble.smk"
include: "workflow/rules/viewer.smk"
include: "workflow/rules/render.smk"
include: "workflow/rules/qc.smk"
include: "workflow/rules/report.smk"


rule all:
    default_target: True
    input:
        P.all_targets(),


# A short summary: whether the run failed and in which rule (its log and the error), then
# every warning and error the stages' checks found (results/qc.html has them all, with the
# figures). `log` is Snakemake's own log file(s) of this run.
onsuccess:
    print_run_summary(log, failed=False)


onerror:
    print_run_summary(log, failed=True)
