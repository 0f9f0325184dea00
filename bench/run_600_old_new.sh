#!/usr/bin/env bash
# Issue #31's first done-when line: the same 600-slice 3000x2400 run, same machine, one sitting,
# the old commit and the new side by side (wall <= 0.5x of the old; every job <= 4 GB).
#
#   bench/run_600_old_new.sh [NEW_CHECKOUT] [OLD_COMMIT]
#
# OLD_COMMIT (default 938a04c) is the code of the 1,074 s row of bench/results.md (2026-12-17:
# the run started after 804cbe9/c6942f1, the fast background flattening; 938a04c adds only
# README lines to c6942f1, and a8e3df8, 08:41, came after it). NEW_CHECKOUT defaults to the
# checkout holding this script. Both run with this checkout's bench/bench_scale.py (the same
# harness: wall, each job's s, CPU s, MB read from disk, max_rss), one after the other in one
# folder tree, each with its photos dropped from the page cache first (--cold), `--cores 2`, then
# the mask-edit rerun; the two tables side by side go to $WORK/side_by_side.md. About 30-40 min on
# a quiet 2-core machine. Needs the 600 photos (bench/README.md "bench_scale") in $DATA.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
NEW="${1:-$HERE}"
OLD_COMMIT="${2:-938a04c}"
DATA="${DATA:-/work/bigdata/scale600}"
WORK="${WORK:-/work/bigdata/old_new600}"
PY="${PY:-$HERE/.venv/bin/python}"
OLD="$WORK/code_$OLD_COMMIT"

mkdir -p "$WORK"
if [ ! -e "$OLD/Snakefile" ]; then  # the old code as a detached worktree of this repository
    git -C "$HERE" worktree add --detach "$OLD" "$OLD_COMMIT"
fi
test -d "$DATA/whole/photos" || { echo "no photos in $DATA/whole/photos: generate them first (bench/README.md)" >&2; exit 1; }

run() {  # run <label> <checkout>
    PYTHONPATH="$2/src" MPLBACKEND=Agg nice -n 0 "$PY" "$HERE/bench/bench_scale.py" --slices 600 --cores 2 --cold \
        --data "$DATA" --work "$WORK/$1" --code "$2" 2>&1 | tee "$WORK/$1.log"
}
uptime | tee "$WORK/uptime_before.txt"
run old "$OLD"
run new "$NEW"
uptime | tee "$WORK/uptime_after.txt"
"$PY" "$HERE/bench/bench_scale.py" --work "$WORK" \
    --side-by-side "$WORK/old/scale_results.json" "$WORK/new/scale_results.json"
echo "written $WORK/side_by_side.md (and $WORK/old/scale_results.md, $WORK/new/scale_results.md)"
echo "afterwards: git -C $HERE worktree remove --force $OLD"
