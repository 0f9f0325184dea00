# Slurm cluster profile for users: copy it, set your account/partition, then
#   snakemake --workflow-profile profiles/slurm
# Every rule requests threads, mem_mb and runtime computed from the specimen's size;
# light aggregation rules are local. Needs snakemake-executor-plugin-slurm 2.8: `make slurm` (requirements-slurm.txt).
executor: slurm
jobs: 50
latency-wait: 30
retries: 1
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true
default-resources:
  slurm_account: "your_account"
  slurm_partition: "your_partition"
  mem_mb: 2000
  runtime: 60
# No `code` trigger: Snakemake's compares each script's modification time with its outputs',
# so a clone (fresh times) given a copy of results/ and .snakemake/ would rerun everything.
# Each rule's `code` parameter (its modules and its script, by content) reruns what a changed
# script or algorithm made instead.
rerun-triggers: [mtime, params, input, software-env]
