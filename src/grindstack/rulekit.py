"""Glue shared by the rule scripts in ``workflow/scripts/`` (the only place that knows
about Snakemake's ``snakemake`` object besides the Snakefile)."""

from __future__ import annotations

import logging
import sys
import time
from contextlib import contextmanager

from grindstack.io import InputError, set_max_image_mpx
from grindstack.params import DiscoveryParams

__all__ = ["rule_run"]


def logger_for(snakemake, name: str) -> logging.Logger:
    """A logger writing to the rule's ``log:`` file (and to stderr)."""
    log = logging.getLogger(f"grindstack.{name}")
    log.handlers.clear()
    log.setLevel(logging.INFO)
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    if snakemake.log:
        fh = logging.FileHandler(str(snakemake.log[0]), mode="w", encoding="utf-8")
        fh.setFormatter(fmt)
        log.addHandler(fh)
    sh = logging.StreamHandler(sys.stderr)
    sh.setFormatter(fmt)
    log.addHandler(sh)
    log.propagate = False
    return log


@contextmanager
def rule_run(snakemake, name: str):
    """Run a rule's body: log its start/end and turn bad input into a one-line error. Images
    larger than the config's ``discovery.max_image_mpx`` are refused before decoding."""
    set_max_image_mpx((snakemake.config.get("discovery") or {}).get("max_image_mpx", DiscoveryParams.max_image_mpx))
    log = logger_for(snakemake, name)
    t0 = time.perf_counter()
    log.info("start %s (wildcards: %s)", name, dict(snakemake.wildcards.items()))
    try:
        yield log
    except InputError as e:
        log.error("%s", e)
        sys.exit(f"grindstack {name}: {e}")
    log.info("done %s in %.1f s", name, time.perf_counter() - t0)
