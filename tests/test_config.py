"""Specimen sheet and config validation (grindstack.config)."""

from pathlib import Path

import pytest
import yaml

from grindstack import config as gcfg
from grindstack.io import InputError

REPO = Path(__file__).resolve().parents[1]
SHEET_SCHEMA = REPO / "workflow" / "schemas" / "specimens.schema.yaml"
CONFIG_SCHEMA = REPO / "workflow" / "schemas" / "config.schema.yaml"
HEADER = "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\n"


def _sheet(tmp_path, text):
    p = tmp_path / "specimens.tsv"
    p.write_text(text, encoding="utf-8")
    return p


def test_default_sheet_and_config_are_valid():
    cfg = gcfg.validate_config(yaml.safe_load((REPO / "config" / "config.yaml").read_text()), CONFIG_SCHEMA)
    sheet = gcfg.load_sheet(REPO / "config" / "specimens.tsv", SHEET_SCHEMA)
    assert set(sheet) == {"demo_part", "demo_counterpart"}
    p = gcfg.specimen_params(cfg, sheet["demo_part"])
    assert p["units"] == {"slice_spacing_um": 40.0, "pixel_size_um": 40.0}
    assert p["volume"]["channel"] == "red"


def test_ci_config_is_valid():
    cfg = gcfg.validate_config(yaml.safe_load((REPO / ".test" / "config" / "config.yaml").read_text()), CONFIG_SCHEMA)
    assert cfg["mesh"]["decimate_ratio"] == 0.25  # defaults filled in
    assert "frames" in cfg["render"] and cfg["render"]["frames"] == 4


def test_overrides(tmp_path):
    p = _sheet(tmp_path, "specimen\traw_dir\tslice_spacing_um\tpixel_size_um\tchannel\tthreshold\tcrop\tz_factor\n"
               "a1\traw/a1\t30\t12.5\t0.5,0.5,0\t120\t10,20,300,400\t2\n")
    cfg = gcfg.validate_config(yaml.safe_load((REPO / "config" / "config.yaml").read_text()), CONFIG_SCHEMA)
    par = gcfg.specimen_params(cfg, gcfg.load_sheet(p, SHEET_SCHEMA)["a1"])
    assert par["volume"]["channel"] == [0.5, 0.5, 0.0]
    assert par["threshold"]["value"] == 120.0
    assert par["register"]["crop"] == [10, 20, 300, 400]
    assert par["volume"]["z_factor"] == 2
    assert par["units"]["pixel_size_um"] == 12.5


@pytest.mark.parametrize(
    "row, message",
    [
        ("../x\traw\t30\t10\n", r"line 3, column specimen: .*does not match.*ids may hold"),
        ("my specimen\traw\t30\t10\n", r"line 3, column specimen"),
        ("a/b\traw\t30\t10\n", r"line 3, column specimen"),
        ("ok\traw\t-30\t10\n", r"line 3, column slice_spacing_um: -30.0 is less than or equal to the minimum of 0"),
        ("ok\traw\t30\t0\n", r"line 3, column pixel_size_um"),
        ("ok\traw\tthirty\t10\n", r"line 3, column slice_spacing_um: 'thirty' is not a number"),
        ("ok\t\t30\t10\n", r"line 3: 'raw_dir' is a required property"),
    ],
)
def test_bad_rows_name_line_and_column(tmp_path, row, message):
    p = _sheet(tmp_path, "# a comment line\n" + HEADER + row)
    with pytest.raises(InputError, match=message):
        gcfg.load_sheet(p, SHEET_SCHEMA)


def test_unknown_and_missing_columns(tmp_path):
    with pytest.raises(InputError, match=r"unknown column\(s\) 'colour'"):
        gcfg.load_sheet(_sheet(tmp_path, HEADER.strip() + "\tcolour\na\tb\t1\t1\tred\n"), SHEET_SCHEMA)
    with pytest.raises(InputError, match=r"missing required column\(s\) pixel_size_um"):
        gcfg.load_sheet(_sheet(tmp_path, "specimen\traw_dir\tslice_spacing_um\na\tb\t1\n"), SHEET_SCHEMA)


def test_duplicate_specimen(tmp_path):
    with pytest.raises(InputError, match="listed twice"):
        gcfg.load_sheet(_sheet(tmp_path, HEADER + "a\tb\t1\t1\na\tc\t1\t1\n"), SHEET_SCHEMA)


def test_config_wrong_types_name_the_key():
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    cfg["volume"]["xy_factor"] = "two"
    cfg["render"]["samples"] = -1
    with pytest.raises(InputError) as e:
        gcfg.validate_config(cfg, CONFIG_SCHEMA)
    assert "volume.xy_factor: 'two' is not of type 'integer'" in str(e.value)
    assert "render.samples" in str(e.value)


def test_config_unknown_key():
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    cfg["mesh"]["smoothness"] = 3
    with pytest.raises(InputError, match="smoothness"):
        gcfg.validate_config(cfg, CONFIG_SCHEMA)
