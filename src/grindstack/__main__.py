"""Command line: ``python -m grindstack verify`` (run in the workflow folder).

``verify`` compares the SHA-256 recorded for every input in the ``*.provenance.json``
files under ``results/`` with the files now and names those that differ (a photo, mask or
correction replaced since the product was made, e.g. by a copy with an older time that
Snakemake's time check does not see), with the command that remakes what used them.
Exit status 0 when everything matches, 1 when something differs.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from grindstack import layout
from grindstack.provenance import verify_provenance


def _verify(args) -> int:
    workdir = Path(args.directory)
    results = Path(args.results)
    if not results.is_absolute():
        results = workdir / results
    if not results.is_dir():
        print(f"grindstack verify: {results} does not exist; run it in the workflow folder (or give --directory)",
              file=sys.stderr)
        return 2
    out = verify_provenance(results, workdir=workdir)
    for d in out["differ"]:
        used = ", ".join(d["products"][:3]) + (" …" if len(d["products"]) > 3 else "")
        print(f"{d['status'].upper()}: {d['path']} differs from its SHA-256 in {d['recorded_in'][0]}"
              f"{f' (and {len(d['recorded_in']) - 1} more)' if len(d['recorded_in']) > 1 else ''}; used by {used}")
    if out["differ"]:
        products = sorted({p for d in out["differ"] for p in d["products"]})
        print(f"grindstack verify: {len(out['differ'])} of {out['files']} input files differ from the provenance of "
              f"{out['records']} products; remake what used them with:\n  snakemake --cores 2 --forcerun "
              + " ".join(shlex.quote(p) for p in products))
        return 1
    print(f"grindstack verify: all {out['files']} input files of {out['records']} products match their recorded SHA-256")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m grindstack", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    v = sub.add_parser("verify", help="compare the recorded SHA-256 of every input with the files now")
    v.add_argument("--directory", "-d", default=".", help="the workflow folder (default: the current one)")
    v.add_argument("--results", default=layout.RES, help="results folder, relative to --directory")
    args = ap.parse_args(argv)
    return _verify(args)


if __name__ == "__main__":
    sys.exit(main())
