"""Configuration: the specimen sheet, the config file, and per-specimen parameters.

Both are validated against the JSON schemas in ``workflow/schemas/``; errors name the
row and column (sheet) or the key (config) and say what was expected. The Snakefile
calls these functions at parse time, so a bad sheet fails before any job runs.
"""

from __future__ import annotations

import copy
import csv
from pathlib import Path

import jsonschema
import yaml

from .io import InputError

SHEET_NUMBER_COLUMNS = {"slice_spacing_um": float, "pixel_size_um": float}
SHEET_INT_COLUMNS = {"xy_factor": int, "z_factor": int}


def _load_schema(path: Path) -> dict:
    with open(path, encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def _with_defaults(schema: dict, instance: dict) -> dict:
    """Fill ``default`` values of the schema's object properties into ``instance``."""
    out = copy.deepcopy(instance)
    for key, sub in schema.get("properties", {}).items():
        if "default" in sub and key not in out:
            out[key] = copy.deepcopy(sub["default"])
        elif sub.get("type") == "object" and key not in out:
            out[key] = {}
        if sub.get("type") == "object" and isinstance(out.get(key), dict):
            out[key] = _with_defaults(sub, out[key])
    return out


def _where(error: jsonschema.ValidationError) -> str:
    return ".".join(str(p) for p in error.absolute_path) or "(top level)"


def validate_config(config: dict, schema_path: Path) -> dict:
    """Validate ``config`` and return a copy with the schema defaults filled in."""
    schema = _load_schema(schema_path)
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(config), key=lambda e: list(e.absolute_path))
    if errors:
        lines = [f"  {_where(e)}: {e.message}" for e in errors[:10]]
        raise InputError("config/config.yaml is invalid:\n" + "\n".join(lines) + "\nsee config/README.md")
    return _with_defaults(schema, config)


def load_sheet(path: Path, schema_path: Path) -> dict[str, dict]:
    """Read and validate the specimen sheet (TSV). Returns ``{specimen: row}`` with numbers
    converted and empty optional cells dropped. Errors name the row and column."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: specimen sheet not found; create it (see config/README.md)")
    schema = _load_schema(schema_path)
    allowed = set(schema["properties"])
    with open(path, encoding="utf-8", newline="") as fh:
        numbered = [(i, ln) for i, ln in enumerate(fh, start=1) if ln.strip() and not ln.lstrip().startswith("#")]
    lines = [ln for _, ln in numbered]
    reader = csv.DictReader(lines, delimiter="\t")
    columns = [c.strip() for c in (reader.fieldnames or [])]
    unknown = [c for c in columns if c not in allowed]
    if unknown:
        raise InputError(
            f"{path}: unknown column(s) {', '.join(map(repr, unknown))}; allowed columns: "
            f"{', '.join(sorted(allowed))} (is the file tab-separated?)"
        )
    missing = [c for c in schema["required"] if c not in columns]
    if missing:
        raise InputError(f"{path}: missing required column(s) {', '.join(missing)}")
    validator = jsonschema.Draft202012Validator(schema)
    specimens: dict[str, dict] = {}
    for index, raw in enumerate(reader, start=1):
        rowno = numbered[index][0]  # the line number in the file
        row = {}
        for key, value in raw.items():
            if key is None:
                raise InputError(f"{path}: line {rowno} has more cells than the header has columns")
            value = (value or "").strip()
            if value == "":
                continue
            key = key.strip()
            conv = SHEET_NUMBER_COLUMNS.get(key) or SHEET_INT_COLUMNS.get(key)
            if conv is not None:
                try:
                    value = conv(value)
                except ValueError:
                    raise InputError(
                        f"{path}: line {rowno}, column {key}: {value!r} is not a "
                        f"{'number' if conv is float else 'whole number'}"
                    ) from None
            row[key] = value
        for e in validator.iter_errors(row):
            col = _where(e)
            if e.validator == "required":
                raise InputError(f"{path}: line {rowno}: {e.message}")
            hint = ""
            if col == "specimen":
                hint = " (ids may hold letters, digits, '.', '_' and '-', and start with a letter or digit)"
            raise InputError(f"{path}: line {rowno}, column {col}: {e.message}{hint}")
        sid = row["specimen"]
        if sid in specimens:
            raise InputError(f"{path}: line {rowno}: specimen {sid!r} is listed twice")
        specimens[sid] = row
    if not specimens:
        raise InputError(f"{path}: the specimen sheet lists no specimens")
    return specimens


def _parse_list(text: str, conv):
    return [conv(v) for v in text.split(",")]


def specimen_params(config: dict, row: dict) -> dict:
    """The parameters of every stage for one specimen: config values with the sheet's
    per-specimen overrides applied. Returns ``{stage: {key: value}}``."""
    p = {k: copy.deepcopy(config[k]) for k in ("discovery", "register", "video", "volume", "threshold", "mesh")}
    if "channel" in row:
        ch = row["channel"]
        p["volume"]["channel"] = _parse_list(ch, float) if "," in ch else ch
    if "threshold" in row:
        t = row["threshold"]
        p["threshold"]["value"] = t if t == "auto" else float(t)
    if "register_method" in row:
        p["register"]["method"] = row["register_method"]
    if "corner" in row:
        p["register"]["corner"] = row["corner"]
    if "crop" in row:
        c = row["crop"]
        p["register"]["crop"] = c if c == "auto" else _parse_list(c, int)
    for k in ("xy_factor", "z_factor"):
        if k in row:
            p["volume"][k] = int(row[k])
    if "order" in row:
        p["discovery"]["order"] = row["order"]
    p["units"] = {"slice_spacing_um": float(row["slice_spacing_um"]), "pixel_size_um": float(row["pixel_size_um"])}
    return p
