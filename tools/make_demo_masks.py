"""Regenerate the demo's shipped retouch masks (retouch/demo_part/) from the simulator's
truth. Run after changing the simulator or the demo's `simulate:` / crop settings:

    .venv/bin/python tools/make_demo_masks.py

tests/test_demo.py fails while the shipped masks are out of date.
"""

import shutil
import tempfile
from pathlib import Path

import yaml

from grindstack import config as gcfg
from grindstack.io import write_image
from grindstack.simulate import simulate_run
from grindstack.simulate.truth import truth_retouch_masks

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    schemas = REPO / "workflow" / "schemas"
    cfg = gcfg.validate_config(yaml.safe_load((REPO / "config" / "config.yaml").read_text()),
                               schemas / "config.schema.yaml")
    sheet = gcfg.load_sheet(REPO / "config" / "specimens.tsv", schemas / "specimens.schema.yaml")
    crop = gcfg.specimen_params(cfg, sheet["demo_part"])["register"]["crop"]
    out = REPO / "retouch" / "demo_part"
    with tempfile.TemporaryDirectory() as tmp:
        simulate_run(Path(tmp) / "sim", **cfg["simulate"]["demo"])
        masks = truth_retouch_masks(Path(tmp) / "sim" / "part", crop)
    if out.exists():
        shutil.rmtree(out)
    for name, rgb in masks.items():
        write_image(out / f"{name}.png", rgb)
    print(f"wrote {len(masks)} masks to {out}")


if __name__ == "__main__":
    main()
