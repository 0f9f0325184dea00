# Local runs: `snakemake --cores 2 --workflow-profile profiles/default` (what `make run` does).
cores: 2
printshellcmds: true
show-failed-logs: true
keep-going: false
rerun-incomplete: true
resources:
  mem_mb: 20000
default-resources:
  mem_mb: 1000
  runtime: 30
# No `code` trigger: Snakemake's compares each script's modification time with its outputs',
# so a clone (fresh times) given a copy of results/ and .snakemake/ would rerun everything.
# Each rule's `code` parameter (its modules and its script, by content) reruns what a changed
# script or algorithm made instead.
rerun-triggers: [mtime, params, input, software-env]
