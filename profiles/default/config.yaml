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
