"""The schemas are the one source of the configuration's defaults and descriptions, and
config/README.md says what they say.

How config/README.md is checked (the rule, so a failure here says which side to fix):

* Key paths. A schema key's path joins its names with dots (``register.crop_margin_px``);
  an open mapping (``additionalProperties``: the entries of ``simulate``, ``dissections``,
  ``assemblies``) adds one ``<...>`` placeholder (README: ``simulate.<name>.seed``,
  ``dissections.<specimen>.<name>.roi``; any word in angle brackets matches), a list's
  items add ``[]`` (``assemblies.<name>.parts[].part``), and the branches of a ``oneOf``
  add their keys to the same path (``...placement.mirror``).
* Tables. Every markdown table whose header is ``key | default | meaning`` is a config
  table, every one whose header is ``column | required | meaning`` a sheet table. Each row
  documents exactly one key: its first cell is one backticked path and nothing else (no
  "``a``, ``b``" rows), and cells hold no ``|``.
* The config tables list every key that holds a value (all but the mappings of keys:
  sections such as ``register`` and open-mapping entries such as ``simulate.<name>`` may
  have a row, but need not), once each, and no key the schema lacks.
* The default cell: where the schema has a ``default`` the cell starts with a backticked
  YAML value equal to it (``6``, ``auto``, ``[0.8, 0.72, 0.6]``; text may follow). Where it
  has none the cell does not start with a backtick: ``required`` for a required key and
  only then, else words (``—``, ``from the preset``, ``by position``).
* The sheet tables list exactly the columns of the sheet schema; ``required`` is ``yes``
  for the schema's required columns and ``no`` for the others.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from grindstack import config as gcfg
from grindstack.config import PHOTO_SPACING_COLUMNS

REPO = Path(__file__).resolve().parents[1]
CONFIG_SCHEMA = REPO / "workflow" / "schemas" / "config.schema.yaml"
SHEET_SCHEMA = REPO / "workflow" / "schemas" / "specimens.schema.yaml"
README = REPO / "config" / "README.md"
CONFIG = REPO / "config" / "config.yaml"
SHEET = REPO / "config" / "specimens.tsv"


def _load(path: Path) -> dict:
    return yaml.safe_load(path.read_text(encoding="utf-8"))


def _resolve(node: dict, root: dict) -> dict:
    ref = node.get("$ref")
    if isinstance(ref, str):
        assert ref.startswith("#/"), ref
        for part in ref[2:].split("/"):
            root = root[part]
        return root
    return node


def _children(node: dict, root: dict):
    """(properties, additionalProperties schema or None, items schema or None, required)
    of a schema node, its $ref and the branches of its oneOf/anyOf/allOf together."""
    props, extra, items, required = {}, None, None, set()
    todo = [_resolve(node, root)]
    while todo:
        n = todo.pop()
        props.update(n.get("properties", {}))
        required |= set(n.get("required", []))
        if isinstance(n.get("additionalProperties"), dict):
            extra = n["additionalProperties"]
        if isinstance(n.get("items"), dict):
            items = n["items"]
        for key in ("oneOf", "anyOf", "allOf"):
            todo += [_resolve(b, root) for b in n.get(key, [])]
    return props, extra, items, required


@dataclass
class Key:
    path: str  # README spelling, placeholders as <*>
    node: dict  # the schema node as written (a description sits beside a $ref)
    resolved: dict
    required: bool

    @property
    def has_default(self) -> bool:
        return "default" in self.node or "default" in self.resolved

    @property
    def default(self):
        return self.node["default"] if "default" in self.node else self.resolved["default"]

    @property
    def is_mapping(self) -> bool:
        return self.resolved.get("type") == "object"


def schema_keys(schema: dict) -> list[Key]:
    """Every key of a schema at every depth (see the module docstring for the paths)."""
    out: list[Key] = []

    def walk(node, prefix):
        props, extra, items, required = _children(node, schema)
        for name, sub in props.items():
            path = f"{prefix}.{name}" if prefix else name
            out.append(Key(path, sub, _resolve(sub, schema), name in required))
            walk(sub, path)
        if extra is not None:
            path = f"{prefix}.<*>"
            out.append(Key(path, extra, _resolve(extra, schema), False))
            walk(extra, path)
        if items is not None:
            walk(items, f"{prefix}[]")

    walk(schema, "")
    return out


def _norm(path: str) -> str:
    return re.sub(r"<[^<>]+>", "<*>", path)


def _same(a, b) -> bool:
    """Equal as configuration values: 0 and 0.0 are, true and 1 are not."""
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def readme_tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """The markdown tables of ``text``: (header cells, rows of cells)."""
    tables, header, rows = [], None, []
    for line in [*text.splitlines(), ""]:
        s = line.strip()
        if s.startswith("|") and s.endswith("|"):
            cells = [c.strip() for c in s[1:-1].split("|")]
            if header is None:
                header = cells
            elif not all(re.fullmatch(r":?-+:?", c) for c in cells):
                assert len(cells) == len(header), f"config/README.md: row with {len(cells)} cells: {line}"
                rows.append(cells)
        elif header is not None:
            tables.append((header, rows))
            header, rows = None, []
    return tables


def _rows(header: list[str]) -> list[list[str]]:
    tables = [rows for h, rows in readme_tables(README.read_text(encoding="utf-8")) if h == header]
    assert tables, f"config/README.md has no table with the header {' | '.join(header)}"
    rows = [r for t in tables for r in t]
    assert rows, f"config/README.md: the {' | '.join(header)} tables are empty"
    return rows


def _one_key(cell: str) -> str:
    m = re.fullmatch(r"`([^`]+)`", cell)
    assert m, f"config/README.md: the first cell {cell!r} must be exactly one backticked key"
    return m.group(1)


@pytest.fixture(scope="module")
def config_keys() -> list[Key]:
    keys = schema_keys(_load(CONFIG_SCHEMA))
    assert len(keys) > 80, [k.path for k in keys]  # the config has about a hundred keys
    return keys


@pytest.fixture(scope="module")
def sheet_keys() -> list[Key]:
    keys = schema_keys(_load(SHEET_SCHEMA))
    assert {k.path for k in keys} >= {"specimen", "raw_dir", "slice_spacing_um", "pixel_size_um"}
    return keys


# ------------------------------------------------------------------ (1) descriptions


def test_the_key_walk_sees_every_depth(config_keys):
    """The walk reaches open mappings, list items and oneOf branches (else the checks below
    would silently skip them)."""
    paths = {k.path for k in config_keys}
    for p in ("specimens", "register.crop_margin_px", "simulate.<*>.seed", "dissections.<*>.<*>.roi",
              "assemblies.<*>.parts[].part", "assemblies.<*>.parts[].placement.mirror", "render.xray_colormap"):
        assert p in paths, p


@pytest.mark.parametrize("which", ["config", "sheet"])
def test_every_key_has_a_description(which, config_keys, sheet_keys):
    keys = config_keys if which == "config" else sheet_keys
    missing = [k.path for k in keys if not str(k.node.get("description") or "").strip()]
    assert not missing, f"{which} schema: keys without a description: {missing}"


def test_descriptions_state_the_unit_of_a_unit_suffixed_key(config_keys, sheet_keys):
    units = {"_um": "µm", "_px": "px", "_mm": "mm", "_mm3": "mm³", "_deg": "degree"}
    checked, wrong = 0, []
    for k in config_keys + sheet_keys:
        for suffix, unit in units.items():
            if k.path.endswith(suffix):
                checked += 1
                if unit not in k.node.get("description", ""):
                    wrong.append((k.path, unit))
    assert checked >= 15, checked  # *_um, *_px, *_mm, *_mm3, *_deg keys of both schemas
    assert not wrong, f"descriptions that do not name their unit: {wrong}"


# ------------------------------------------------------------------ (2) config/README.md


def test_readme_config_tables_match_the_schema(config_keys):
    by_path = {k.path: k for k in config_keys}
    rows = _rows(["key", "default", "meaning"])
    listed = [_norm(_one_key(r[0])) for r in rows]
    dupes = sorted({p for p in listed if listed.count(p) > 1})
    assert not dupes, f"config/README.md lists these keys twice: {dupes}"
    unknown = [p for p in listed if p not in by_path]
    assert not unknown, f"config/README.md lists keys the schema lacks: {unknown}"
    values = [k.path for k in config_keys if not k.is_mapping]
    assert len(values) > 70, values
    absent = [p for p in values if p not in listed]
    assert not absent, f"config/README.md does not list these schema keys: {absent}"
    wrong = []
    for path, (_, cell, _) in zip(listed, rows, strict=True):
        k = by_path[path]
        if k.has_default:
            m = re.match(r"`([^`]*)`", cell)
            if not m or not _same(yaml.safe_load(m.group(1)), k.default):
                wrong.append(f"{path}: README default {cell!r}, schema default {k.default!r}")
        elif cell.startswith("`"):
            wrong.append(f"{path}: the schema has no default, the README gives {cell!r}")
        elif (cell == "required") != k.required:
            wrong.append(f"{path}: README says {cell!r}, the schema says {'required' if k.required else 'optional'}")
    assert not wrong, "config/README.md disagrees with config.schema.yaml:\n" + "\n".join(wrong)


def test_readme_sheet_table_matches_the_schema(sheet_keys):
    rows = _rows(["column", "required", "meaning"])
    listed = {_one_key(r[0]): r[1] for r in rows}
    assert len(listed) == len(rows), "config/README.md lists a sheet column twice"
    schema = {k.path: k for k in sheet_keys}
    assert set(listed) == set(schema), (sorted(set(listed) - set(schema)), sorted(set(schema) - set(listed)))
    # the spacing columns are required for photographs only (config.PHOTO_SPACING_COLUMNS): the
    # schema cannot say so, the code checks it, and the README says "photos: yes"
    expected = {c: "yes" if schema[c].required else ("photos: yes" if c in PHOTO_SPACING_COLUMNS else "no")
                for c in listed}
    assert set(PHOTO_SPACING_COLUMNS) <= set(listed)
    wrong = {c: cell for c, cell in listed.items() if cell != expected[c]}
    assert not wrong, f"config/README.md: the required cell is wrong for {wrong}"


def test_the_readme_check_can_fail():
    """The table parser and the key rule reject what they should (a check that cannot fail
    checks nothing)."""
    text = "| key | default | meaning |\n|---|---|---|\n| `a.b` | `6` | x |\n| `c`, `d` | | y |\n\nprose\n"
    ((header, rows),) = readme_tables(text)
    assert header == ["key", "default", "meaning"] and len(rows) == 2
    assert _one_key(rows[0][0]) == "a.b"
    with pytest.raises(AssertionError):
        _one_key(rows[1][0])
    assert _norm("dissections.<specimen>.<name>.roi") == "dissections.<*>.<*>.roi"
    assert _same(0, 0.0) and not _same(True, 1) and not _same([1, 2], [1, 2, 3]) and _same("auto", "auto")


# ------------------------------------------------------------------ (3) config.yaml and the defaults


def _instance_paths(inst, node, root, prefix=""):
    """The schema path of every key set in ``inst`` (unknown keys get a path the schema lacks)."""
    props, extra, items, _ = _children(node, root) if node is not None else ({}, None, None, set())
    if isinstance(inst, dict):
        for name, value in inst.items():
            if name in props:
                path, sub = (f"{prefix}.{name}" if prefix else name), props[name]
            elif extra is not None:
                path, sub = f"{prefix}.<*>", extra
            else:
                path, sub = (f"{prefix}.{name}" if prefix else name) + " (unknown)", None
            yield path
            yield from _instance_paths(value, sub, root, path)
    elif isinstance(inst, list) and items is not None:
        for value in inst:
            yield from _instance_paths(value, items, root, f"{prefix}[]")


def test_shipped_config_validates_and_sets_only_schema_keys(config_keys):
    raw = _load(CONFIG)
    gcfg.validate_config(raw, CONFIG_SCHEMA)  # raises InputError when invalid
    schema = _load(CONFIG_SCHEMA)
    paths = list(_instance_paths(raw, schema, schema))
    assert len(paths) > 60, paths  # the shipped config sets most keys
    known = {k.path for k in config_keys}
    assert not [p for p in paths if p not in known], [p for p in paths if p not in known]
    assert "assemblies.<*>.parts[].placement" in paths and "simulate.<*>.seed" in paths


def test_the_instance_walk_finds_an_unknown_key():
    schema = _load(CONFIG_SCHEMA)
    paths = list(_instance_paths({"register": {"crop_margin": 6}, "simulate": {"x": {"seed": 1}}}, schema, schema))
    assert paths == ["register", "register.crop_margin (unknown)", "simulate", "simulate.<*>", "simulate.<*>.seed"]


def test_shipped_sheet_loads_with_schema_columns():
    header = next(ln for ln in SHEET.read_text(encoding="utf-8-sig").splitlines()
                  if ln.strip() and not ln.startswith("#")).split("\t")
    columns = set(_load(SHEET_SCHEMA)["properties"])
    assert header and set(header) <= columns, set(header) - columns
    rows = gcfg.load_sheet(SHEET, SHEET_SCHEMA)
    assert rows and all(set(r) <= columns for r in rows.values())


def _at(cfg, path: str):
    """The value at a schema path in a config with one entry per open mapping (the first
    list item for ``[]``); KeyError where it is missing."""
    node = cfg
    for part in re.split(r"\.|(?=\[\])", path):
        if part == "[]":
            node = node[0]
        elif part == "<*>":
            (node,) = node.values()
        else:
            node = node[part]
    return node


def test_validate_config_fills_in_every_schema_default(config_keys):
    """The schema's defaults are the ones the workflow gets: validate_config fills each one
    in where the key is left out (a default beside a $ref, for instance, would be lost)."""
    minimal = {
        "specimens": "config/specimens.tsv",
        "simulate": {"s": {"seed": 1, "n_slices": 8, "height": 64, "width": 64, "pixel_size_um": 40,
                           "slice_spacing_um": 40}},
        "dissections": {"sp": {"d": {}}},
        "assemblies": {"a": {"parts": [{"part": "p"}, {"part": "q"}]}},
    }
    filled = gcfg.validate_config(minimal, CONFIG_SCHEMA)
    with_default = [k for k in config_keys if k.has_default and not k.is_mapping]  # (qc: {} is then filled)
    assert len(with_default) >= 55, [k.path for k in with_default]
    wrong = []
    for k in with_default:
        try:
            got = _at(filled, k.path)
        except (KeyError, IndexError, ValueError):
            wrong.append(f"{k.path}: not filled in (schema default {k.default!r})")
            continue
        if not _same(got, k.default):
            wrong.append(f"{k.path}: filled in as {got!r}, schema default {k.default!r}")
    assert not wrong, "\n".join(wrong)
    assert _at(filled, "assemblies.<*>.parts[].part") == "p"  # the path reader itself
