# Single-node Slurm in CI (no accounting database): status via squeue, quick polling.
# Used by tests/test_slurm.py through .ci/slurm-up; not meant for real clusters.
executor: slurm
jobs: 4
max-threads: 2
latency-wait: 5
rerun-incomplete: true
slurm-status-command: squeue
slurm-init-seconds-before-status-checks: 2
seconds-between-status-checks: 1  # (default 10: a chain of short jobs would wait ~10 s at each step)
slurm-keep-successful-logs: true
default-resources:
  slurm_partition: debug
  mem_mb: 1000
  runtime: 30
# No `code` trigger: Snakemake's compares each script's modification time with its outputs',
# so a clone (fresh times) given a copy of results/ and .snakemake/ would rerun everything.
# Each rule's `code` parameter (its modules and its script, by content) reruns what a changed
# script or algorithm made instead.
rerun-triggers: [mtime, params, input, software-env]
