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
        ("../x\traw\t30\t10\n", r"line 3, column specimen: '../x' is not allowed; expected an id of letters, "
                                 r"digits, '.', '_' and '-' that starts with a letter or digit"),
        ("my specimen\traw\t30\t10\n", r"line 3, column specimen"),
        ("a/b\traw\t30\t10\n", r"line 3, column specimen"),
        ("ok\traw\t-30\t10\n", r"line 3, column slice_spacing_um: -30.0 is not allowed; expected a number greater "
                                 r"than 0; fix the cell"),
        ("ok\traw\t30\t0\n", r"line 3, column pixel_size_um"),
        ("ok\traw\tthirty\t10\n", r"line 3, column slice_spacing_um: 'thirty' is not a number"),
        ("ok\t\t30\t10\n", r"line 3: column raw_dir is empty; it is required \(fill the cell\)"),
        # sentences with the allowed values, not the schema's regular expressions (issue 20)
        ("ok\traw\t30\t10\t5 HU\n", r"line 3, column threshold: '5 HU' is not allowed; expected auto or a grey "
                                      r"level \(e.g. 120 or 87.5; -400 or 226 for a CT in HU\); fix the cell"),
        ("ok\traw\t30\t10\t\tpink\n", r"column channel: 'pink' is not allowed; expected red, green, blue, "
                                      r"luminance or three weights r,g,b"),
        ("ok\traw\t30\t10\t\t\t1,2,3\n", r"column crop: '1,2,3' is not allowed; expected auto or a box x0,y0,x1,y1"),
        ("ok\traw\t30\t10\t\t\t\tsideways\n", r"column register_method: 'sideways' is not allowed; expected one "
                                             r"of .*fiducial, intensity, none"),
    ],
)
def test_bad_rows_name_line_and_column(tmp_path, row, message):
    header = HEADER.strip() + "\tthreshold\tchannel\tcrop\tregister_method\n"
    p = _sheet(tmp_path, "# a comment line\n" + header + row)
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
    assert "volume.xy_factor: 'two' is not allowed; expected a whole number of 1 or more" in str(e.value)
    assert "render.samples: -1 is not allowed; expected a whole number of 1 or more" in str(e.value)


def test_config_errors_are_sentences_with_the_allowed_values():
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    cfg["register"]["method"] = "sift"
    cfg["register"]["crop"] = [1, 2, 3]
    cfg["threshold"]["value"] = "high"
    cfg["render"]["roughness"] = 2
    cfg["mesh"]["smoothness"] = 3
    cfg["dissections"] = {"demo_part": {"whole": {"slices": [0, 5]}}}
    cfg["assemblies"]["demo"]["parts"] = [{"part": "demo_part"}]
    with pytest.raises(InputError) as e:
        gcfg.validate_config(cfg, CONFIG_SCHEMA)
    text = str(e.value)
    for line in (
        "register.method: 'sift' is not allowed; expected one of ",
        "register.crop: [1, 2, 3] is not allowed; expected auto or a list of 4 items, each a whole number of 0 or more",
        "threshold.value: 'high' is not allowed; expected auto or a number",
        "render.roughness: 2 is not allowed; expected a number from 0 to 1",
        "mesh: unknown key(s) 'smoothness'; allowed: close_boundary, decimate_faces",
        "dissections.demo_part: 'whole' is a reserved name here; choose another",
        "assemblies.demo.parts: [{'part': 'demo_part'}] has 1 item(s); expected a list of at least 2 items",
    ):
        assert line in text, (line, text)
    assert "^(" not in text and "does not match" not in text


def test_nested_mappings_get_their_defaults():
    """Issue 20: `assemblies.<name>` without icp_refine was a KeyError while building the DAG."""
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    cfg["assemblies"] = {"a": {"parts": [{"part": "demo_part"}, {"part": "demo_counterpart"}]}}
    cfg["dissections"] = {"demo_part": {"head": {"slices": [0, 5]}}}
    cfg["simulate"] = {"s": {"seed": 1, "n_slices": 8, "height": 64, "width": 64, "pixel_size_um": 40,
                             "slice_spacing_um": 40}}
    out = gcfg.validate_config(cfg, CONFIG_SCHEMA)
    assert out["assemblies"]["a"]["icp_refine"] is True and out["assemblies"]["a"]["gap_mm"] == 0
    assert out["dissections"]["demo_part"]["head"] == {"slices": [0, 5], "roi_mode": "keep", "interpolate": False}
    assert out["simulate"]["s"]["split"] == "pair" and out["simulate"]["s"]["image_format"] == "bmp"
    assert out["assemblies"]["a"]["parts"] == [{"part": "demo_part"}, {"part": "demo_counterpart"}]
    # given values are kept
    cfg["assemblies"]["a"]["icp_refine"] = False
    assert gcfg.validate_config(cfg, CONFIG_SCHEMA)["assemblies"]["a"]["icp_refine"] is False


def test_sheet_with_a_byte_order_mark(tmp_path):
    """Excel's "UTF-8 CSV" starts the file with a byte-order mark."""
    p = tmp_path / "specimens.tsv"
    p.write_bytes(b"\xef\xbb\xbf" + (HEADER + "a1\traw\t30\t10\n").encode())
    assert list(gcfg.load_sheet(p, SHEET_SCHEMA)) == ["a1"]


@pytest.mark.parametrize("sid", ["logs", "all", "assemblies", "simulated", "benchmarks", "qc", "LOGS", "Qc"])
def test_reserved_specimen_ids(tmp_path, sid):
    with pytest.raises(InputError, match=rf"line 2, column specimen: '{sid}' is reserved .*reserved ids: all, "
                                         r"assemblies, benchmarks, logs, qc, simulated \(in any case\); rename"):
        gcfg.load_sheet(_sheet(tmp_path, HEADER + f"{sid}\traw\t30\t10\n"), SHEET_SCHEMA)
    gcfg.load_sheet(_sheet(tmp_path, HEADER + f"{sid}_1\traw\t30\t10\n"), SHEET_SCHEMA)  # the suggested name works


def test_specimen_id_length_and_repetition(tmp_path):
    ok = "A" + "".join(f"{i:02d}" for i in range(31)) + "b"
    assert len(ok) == 64
    assert list(gcfg.load_sheet(_sheet(tmp_path, HEADER + f"{ok}\traw\t30\t10\n"), SHEET_SCHEMA)) == [ok]
    with pytest.raises(InputError, match=r"column specimen: .* has 65 characters; use an id .*at most 64 characters"):
        gcfg.load_sheet(_sheet(tmp_path, HEADER + f"{ok}c\traw\t30\t10\n"), SHEET_SCHEMA)
    # what Snakemake refuses (PeriodicWildcardError): one piece repeated 20 times at the end
    with pytest.raises(InputError, match=r"'x' repeated 20 times.*shorten the repetition"):
        gcfg.load_sheet(_sheet(tmp_path, HEADER + "sp" + "x" * 20 + "\traw\t30\t10\n"), SHEET_SCHEMA)
    assert gcfg.load_sheet(_sheet(tmp_path, HEADER + "sp" + "x" * 19 + "\traw\t30\t10\n"), SHEET_SCHEMA)


def test_config_unknown_key():
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    cfg["mesh"]["smoothness"] = 3
    with pytest.raises(InputError, match="smoothness"):
        gcfg.validate_config(cfg, CONFIG_SCHEMA)


# ----------------------------------------------------------------------------- the sheet's steps


def test_sheet_lines_keep_line_numbers_and_drop_comments_and_bom(tmp_path):
    p = tmp_path / "s.tsv"
    p.write_bytes("\ufeff# note\nspecimen\traw_dir\n\n  # indented\na1\traw\n \t \nb2\traw\n".encode())
    assert gcfg.sheet_lines(p) == [(2, "specimen\traw_dir\n"), (5, "a1\traw\n"), (7, "b2\traw\n")]


def test_check_sheet_columns_names_unknown_then_missing():
    schema = {"properties": {"specimen": {}, "raw_dir": {}, "invert": {}}, "required": ["specimen", "raw_dir"]}
    gcfg.check_sheet_columns(Path("s.tsv"), ["specimen", "raw_dir"], schema)
    with pytest.raises(InputError, match=r"^s.tsv: unknown column\(s\) 'colour', 'x'; allowed columns: invert, "
                                         r"raw_dir, specimen \(is the file tab-separated\?\)$"):
        gcfg.check_sheet_columns(Path("s.tsv"), ["specimen", "colour", "x"], schema)
    with pytest.raises(InputError, match=r"^s.tsv: missing required column\(s\) raw_dir$"):
        gcfg.check_sheet_columns(Path("s.tsv"), ["specimen", "invert"], schema)


@pytest.mark.parametrize(("key", "text", "value"), [
    ("invert", "Yes", True), ("invert", "0", False), ("invert", "FALSE", False),
    ("slice_spacing_um", "12.5", 12.5), ("pixel_size_um", "1e1", 10.0), ("z_factor", "3", 3),
    ("channel", "red", "red"), ("threshold", "120", "120"),
])
def test_sheet_cell_converts_by_column(key, text, value):
    got = gcfg.sheet_cell(Path("s.tsv"), 4, key, text)
    assert got == value and type(got) is type(value)


@pytest.mark.parametrize(("key", "text", "message"), [
    ("invert", "maybe", "s.tsv: line 4, column invert: 'maybe' is not true or false (also accepted: yes/no, 1/0); "
                        "fix the cell"),
    ("slice_spacing_um", "thirty", "s.tsv: line 4, column slice_spacing_um: 'thirty' is not a number"),
    ("xy_factor", "2.5", "s.tsv: line 4, column xy_factor: '2.5' is not a whole number"),
])
def test_sheet_cell_errors_name_line_and_column(key, text, message):
    with pytest.raises(InputError) as e:
        gcfg.sheet_cell(Path("s.tsv"), 4, key, text)
    assert str(e.value) == message


def test_sheet_row_strips_converts_and_drops_empty_cells():
    row = gcfg.sheet_row(Path("s.tsv"), 3, {"specimen": " a1 ", " invert ": "yes", "channel": "  ", "order": None,
                                            "z_factor": "2"})
    assert row == {"specimen": "a1", "invert": True, "z_factor": 2}
    with pytest.raises(InputError, match=r"^s.tsv: line 3 has more cells than the header has columns$"):
        gcfg.sheet_row(Path("s.tsv"), 3, {"specimen": "a1", None: ["extra"]})
