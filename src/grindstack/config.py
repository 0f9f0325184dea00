"""Configuration: the specimen sheet, the config file, and per-specimen parameters.

Both are validated against the JSON schemas in ``workflow/schemas/``; errors name the
row and column (sheet) or the key (config) and say what was expected. The Snakefile
calls these functions at parse time, so a bad sheet fails before any job runs.
"""

from __future__ import annotations

import copy
import csv
import re
from pathlib import Path

import jsonschema
import yaml

from grindstack.io import (
    NIFTI_SUFFIXES,
    NRRD_SUFFIXES,
    TIFF_SUFFIXES,
    InputError,
    is_signed_or_float,
    tomo_kind,
)
from grindstack.tomo import TOMO_REGISTER_METHODS

__all__ = ["TOMO_REGISTER_METHODS", "load_sheet", "specimen_params", "validate_config"]

SHEET_NUMBER_COLUMNS = {"slice_spacing_um": float, "pixel_size_um": float, "flatten_sigma_px": float,
                        "min_island_voxels": float}
SHEET_INT_COLUMNS = {"xy_factor": int, "z_factor": int}
SHEET_BOOL_COLUMNS = ("invert",)
#: Columns a specimen of photographs needs; tomographic inputs take them from the header.
PHOTO_SPACING_COLUMNS = ("slice_spacing_um", "pixel_size_um")
_TRUE, _FALSE = ("true", "yes", "1"), ("false", "no", "0")


def _load_schema(path: Path) -> dict:
    with open(path, encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def _resolve(schema: dict, root: dict) -> dict:
    ref = schema.get("$ref")
    if isinstance(ref, str) and ref.startswith("#/"):
        node = root
        for part in ref[2:].split("/"):
            node = node[part]
        return node
    return schema


def _with_defaults(schema: dict, instance, root: dict | None = None):
    """Fill the schema's ``default`` values into ``instance``, at every depth: object
    properties, the values of open mappings (``additionalProperties``: simulate entries,
    assemblies, dissections) and the items of lists (assembly parts)."""
    root = schema if root is None else root
    schema = _resolve(schema, root)
    out = copy.deepcopy(instance)
    if isinstance(out, dict):
        props = schema.get("properties", {})
        for key, sub in props.items():
            sub = _resolve(sub, root)
            if "default" in sub and key not in out:
                out[key] = copy.deepcopy(sub["default"])
            elif sub.get("type") == "object" and key not in out:
                out[key] = {}
            if key in out:
                out[key] = _with_defaults(sub, out[key], root)
        extra = schema.get("additionalProperties")
        if isinstance(extra, dict):
            for key in out:
                if key not in props:
                    out[key] = _with_defaults(extra, out[key], root)
    elif isinstance(out, list) and isinstance(schema.get("items"), dict):
        out = [_with_defaults(schema["items"], v, root) for v in out]
    return out


def _where(error: jsonschema.ValidationError) -> str:
    return ".".join(str(p) for p in error.absolute_path) or "(top level)"


def _num(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _describe(schema: dict, root: dict) -> str:
    """What a schema accepts, in words ("a number greater than 0", "one of a, b")."""
    schema = _resolve(schema, root)
    if "x-expected" in schema:
        return schema["x-expected"]
    if "enum" in schema:
        values = [str(v).lower() if isinstance(v, bool) else str(v) for v in schema["enum"]]
        return values[0] if len(values) == 1 else "one of " + ", ".join(values)
    if "const" in schema:
        return repr(schema["const"])
    for key in ("oneOf", "anyOf"):
        if key in schema:
            return " or ".join(_describe(s, root) for s in schema[key])
    kind = schema.get("type")
    if kind in ("number", "integer"):
        word = "a whole number" if kind == "integer" else "a number"
        lo, hi = schema.get("minimum"), schema.get("maximum")
        if lo is not None and hi is not None:
            return f"{word} from {_num(lo)} to {_num(hi)}"
        bounds = []
        if lo is not None:
            bounds.append(f"of {_num(lo)} or more")
        if "exclusiveMinimum" in schema:
            bounds.append(f"greater than {_num(schema['exclusiveMinimum'])}")
        if hi is not None:
            bounds.append(f"of {_num(hi)} or less")
        if "exclusiveMaximum" in schema:
            bounds.append(f"less than {_num(schema['exclusiveMaximum'])}")
        return word + (" " + " and ".join(bounds) if bounds else "")
    if kind == "boolean":
        return "true or false"
    if kind == "array":
        lo, hi = schema.get("minItems"), schema.get("maxItems")
        items = _describe(schema["items"], root) if isinstance(schema.get("items"), dict) else "values"
        count = f"{lo}" if lo is not None and lo == hi else (f"at least {lo}" if lo else "")
        return f"a list of {count + ' ' if count else ''}items, each {items}"
    if kind == "object":
        return "a mapping (key: value)"
    if kind == "string":
        if "pattern" in schema:
            return schema.get("description") or f"text matching {schema['pattern']}"
        if "maxLength" in schema:
            return f"text of at most {schema['maxLength']} characters"
        return "text"
    return schema.get("description") or "a valid value"


def _sentence(error: jsonschema.ValidationError, root: dict, *, key_word: str = "key") -> str:
    """A schema error as a sentence with the allowed values (not the raw regex)."""
    v, inst, sch = error.validator, error.instance, error.schema

    def shown(x):
        return str(x).lower() if isinstance(x, bool) else repr(x)

    if v == "required":
        missing = [k for k in error.validator_value if not isinstance(inst, dict) or k not in inst]
        return f"{key_word} {', '.join(map(repr, missing))} is required but missing"
    if v == "additionalProperties":
        props = set(sch.get("properties", {}))
        extra = sorted(k for k in inst if k not in props) if isinstance(inst, dict) else []
        allowed = ", ".join(sorted(props)) or "none"
        return f"unknown {key_word}(s) {', '.join(map(repr, extra))}; allowed: {allowed}"
    if v == "not" and ("const" in error.validator_value or "enum" in error.validator_value):
        return f"{shown(inst)} is a reserved name here; choose another"
    if v in ("minLength", "maxLength"):
        return f"{shown(inst)} has {len(inst)} characters; use {_describe(sch, root)}" if v == "maxLength" else (
            f"{shown(inst)} is too short (at least {sch['minLength']} character(s))")
    if v in ("minItems", "maxItems"):
        return f"{shown(inst)} has {len(inst)} item(s); expected {_describe(sch, root)}"
    return f"{shown(inst)} is not allowed; expected {_describe(sch, root)}"


def validate_config(config: dict, schema_path: Path) -> dict:
    """Validate ``config`` and return a copy with the schema defaults filled in."""
    schema = _load_schema(schema_path)
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(config), key=lambda e: [str(p) for p in e.absolute_path])
    if errors:
        lines = [f"  {_where(e)}: {_sentence(e, schema)}" for e in errors[:10]]
        raise InputError("config/config.yaml is invalid:\n" + "\n".join(lines) + "\nsee config/README.md")
    return _with_defaults(schema, config)


#: Specimen ids that would collide with the layout of ``results/`` (its top-level folders
#: and files, and the workflow's target names); compared without regard to case, since
#: macOS and Windows file systems ignore it.
RESERVED_IDS = ("all", "assemblies", "benchmarks", "logs", "qc", "simulated")
#: Longest specimen id (it is a folder name in every output path).
MAX_ID_LENGTH = 64
# Snakemake refuses a wildcard value that ends in one piece repeated 20 times or more
# (its guard against endless rule recursion, PeriodicWildcardError).
_PERIODIC = re.compile(r"((?P<piece>.+?)(?P=piece){19,})$")


def _check_specimen_id(path: Path, rowno: int, sid: str) -> None:
    where = f"{path}: line {rowno}, column specimen"
    if sid.lower() in RESERVED_IDS:
        raise InputError(f"{where}: {sid!r} is reserved (results/ uses it for its own outputs); reserved ids: "
                         f"{', '.join(RESERVED_IDS)} (in any case); rename the specimen, e.g. {sid + '_1'!r}")
    if len(sid) > MAX_ID_LENGTH:
        raise InputError(f"{where}: the id is {len(sid)} characters long; ids may have at most "
                         f"{MAX_ID_LENGTH}; shorten it")
    m = _PERIODIC.search(sid)
    if m:
        raise InputError(f"{where}: {sid!r} ends in {m.group('piece')!r} repeated {len(m.group(1)) // len(m.group('piece'))} "
                         "times, which Snakemake takes for an endless rule recursion (it allows fewer than 20 "
                         "repeats); shorten the repetition")


def load_sheet(path: Path, schema_path: Path) -> dict[str, dict]:
    """Read and validate the specimen sheet (TSV). Returns ``{specimen: row}`` with numbers
    converted and empty optional cells dropped. Errors name the row and column.

    Parameters
    ----------
    path : Path
        The specimen sheet (tab-separated; ``#`` lines and blank lines are skipped).
    schema_path : Path
        Its JSON schema (``workflow/schemas/specimens.schema.yaml``).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: specimen sheet not found; create it (see config/README.md)")
    schema = _load_schema(schema_path)
    numbered = sheet_lines(path)
    reader = csv.DictReader([ln for _, ln in numbered], delimiter="\t")
    columns = [c.strip() for c in (reader.fieldnames or [])]
    check_sheet_columns(path, columns, schema)
    validator = jsonschema.Draft202012Validator(schema)
    specimens: dict[str, dict] = {}
    for index, raw in enumerate(reader, start=1):
        rowno = numbered[index][0]  # the line number in the file
        row = sheet_row(path, rowno, raw)
        _check_sheet_row(path, rowno, row, columns, validator, schema)
        sid = row["specimen"]
        if sid in specimens:
            raise InputError(f"{path}: line {rowno}: specimen {sid!r} is listed twice")
        specimens[sid] = row
    if not specimens:
        raise InputError(f"{path}: the specimen sheet lists no specimens")
    return specimens


def sheet_lines(path: Path) -> list[tuple[int, str]]:
    """The lines of a sheet that hold cells, with their line numbers (from 1): blank lines
    and ``#`` comment lines left out, a UTF-8 byte-order mark dropped.

    Parameters
    ----------
    path : Path
        The specimen sheet.
    """
    # utf-8-sig: a byte-order mark (Excel's "UTF-8 CSV" writes one) is dropped
    with open(path, encoding="utf-8-sig", newline="") as fh:
        return [(i, ln) for i, ln in enumerate(fh, start=1) if ln.strip() and not ln.lstrip().startswith("#")]


def check_sheet_columns(path: Path, columns: list[str], schema: dict) -> None:
    """Every column of the header is known to the schema, and every required one is there.

    Parameters
    ----------
    path : Path
        The sheet (named in the error).
    columns : list of str
        The header's column names (stripped).
    schema : dict
        The sheet's schema (``properties``, ``required``).
    """
    allowed = set(schema["properties"])
    unknown = [c for c in columns if c not in allowed]
    if unknown:
        raise InputError(
            f"{path}: unknown column(s) {', '.join(map(repr, unknown))}; allowed columns: "
            f"{', '.join(sorted(allowed))} (is the file tab-separated?)"
        )
    missing = [c for c in schema["required"] if c not in columns]
    if missing:
        raise InputError(f"{path}: missing required column(s) {', '.join(missing)}")


def sheet_cell(path: Path, rowno: int, key: str, value: str):
    """One non-empty cell converted: a bool for ``SHEET_BOOL_COLUMNS`` (true/yes/1,
    false/no/0), a float or int for the number columns, else the text.

    Parameters
    ----------
    path : Path
        The sheet (named in the error).
    rowno : int
        The cell's line number in the file.
    key : str
        The column (stripped).
    value : str
        The cell (stripped, not empty).
    """
    conv = SHEET_NUMBER_COLUMNS.get(key) or SHEET_INT_COLUMNS.get(key)
    if key in SHEET_BOOL_COLUMNS:
        if value.lower() not in _TRUE + _FALSE:
            raise InputError(f"{path}: line {rowno}, column {key}: {value!r} is not true or false "
                             "(also accepted: yes/no, 1/0); fix the cell")
        return value.lower() in _TRUE
    if conv is not None:
        try:
            return conv(value)
        except ValueError:
            raise InputError(
                f"{path}: line {rowno}, column {key}: {value!r} is not a "
                f"{'number' if conv is float else 'whole number'}"
            ) from None
    return value


def sheet_row(path: Path, rowno: int, raw: dict) -> dict:
    """A row of the sheet as ``{column: value}``: cells stripped and converted
    (:func:`sheet_cell`), empty cells left out.

    Parameters
    ----------
    path : Path
        The sheet (named in the error).
    rowno : int
        The row's line number in the file.
    raw : dict
        The row as ``csv.DictReader`` gives it (key None: cells beyond the header).
    """
    row = {}
    for key, value in raw.items():
        if key is None:
            raise InputError(f"{path}: line {rowno} has more cells than the header has columns")
        value = (value or "").strip()
        if value == "":
            continue
        key = key.strip()
        row[key] = sheet_cell(path, rowno, key, value)
    return row


def _check_sheet_row(path: Path, rowno: int, row: dict, columns: list[str], validator, schema: dict) -> None:
    """A converted row against the schema, the photographs' spacing columns and the id rules."""
    for e in validator.iter_errors(row):
        col = _where(e)
        if e.validator == "required":
            missing = ", ".join(k for k in e.validator_value if k not in row)
            raise InputError(f"{path}: line {rowno}: column {missing} is empty; it is required (fill the cell)")
        raise InputError(f"{path}: line {rowno}, column {col}: {_sentence(e, schema, key_word='column')}; "
                         "fix the cell")
    _check_photo_spacing(path, rowno, row, columns)
    _check_specimen_id(path, rowno, row["specimen"])


def input_kind(raw_dir: str | Path) -> str | None:
    """The tomographic reader a ``raw_dir`` needs (``dicom``, ``nifti``, ``nrrd``, ``tiff``)
    or None for photographs: a folder of images, or an unsigned multi-page TIFF (read page by
    page as slices, as before). A signed or float multi-page TIFF is tomographic.

    Parameters
    ----------
    raw_dir : str or Path
        The sheet's ``raw_dir`` (relative to the workflow folder).
    """
    p = Path(raw_dir)
    kind = tomo_kind(p) if p.exists() else None
    if kind == "tiff":
        try:
            return "tiff" if is_signed_or_float(p) else None
        except Exception:  # noqa: BLE001 - an unreadable TIFF: the photo path's checks explain it
            return None
    return kind


def row_input_kind(row: dict) -> str | None:
    """:func:`input_kind` of a sheet row; an unsigned multi-page TIFF whose row leaves both
    spacing columns empty is read as one calibrated volume too (``tiff``: its ImageJ or OME
    spacing; without one the job asks for the columns).

    Parameters
    ----------
    row : dict
        A row of :func:`load_sheet` (``raw_dir`` and the filled cells).
    """
    kind = input_kind(row["raw_dir"])
    p = Path(row["raw_dir"])
    if kind is None and p.name.lower().endswith(TIFF_SUFFIXES) and p.is_file() and not any(
            c in row for c in PHOTO_SPACING_COLUMNS):
        return "tiff"
    return kind


def _check_photo_spacing(path: Path, rowno: int, row: dict, columns: list[str]) -> None:
    """Photographs need both spacing columns; tomographic inputs may leave them empty. The
    ``window`` column is checked (low below high) and is for tomographic inputs only."""
    tomographic = row_input_kind(row) is not None
    named_tomo = str(row["raw_dir"]).lower().endswith((*NIFTI_SUFFIXES, *NRRD_SUFFIXES, ".dcm"))
    if not tomographic and named_tomo and not Path(row["raw_dir"]).exists():
        return  # a missing file: the workflow says "does not exist", not "fill the spacing"
    if "window" in row:
        low, high = _parse_list(row["window"], float)
        if not tomographic:
            raise InputError(f"{path}: line {rowno}, column window: a display window is for tomographic inputs "
                             "(DICOM, NIfTI, NRRD, signed or float TIFF); empty the cell")
        if low >= high:
            raise InputError(f"{path}: line {rowno}, column window: {row['window']!r} has low >= high; "
                             "give low,high with low below high (e.g. -160,240)")
    if tomographic:
        return
    absent = [c for c in PHOTO_SPACING_COLUMNS if c not in columns]
    if absent:
        raise InputError(f"{path}: missing required column(s) {', '.join(absent)} (raw_dir {row['raw_dir']!r} "
                         f"of line {rowno} is a folder of photos; DICOM, NIfTI and NRRD inputs take the spacing "
                         "from their header)")
    for c in PHOTO_SPACING_COLUMNS:
        if c not in row:
            raise InputError(f"{path}: line {rowno}: column {c} is empty; it is required for photographs "
                             "(fill the cell; DICOM, NIfTI and NRRD inputs take it from their header)")


def _parse_list(text: str, conv):
    return [conv(v) for v in text.split(",")]


def specimen_params(config: dict, row: dict) -> dict:
    """The parameters of every stage for one specimen: config values with the sheet's
    per-specimen overrides applied. Returns ``{stage: {key: value}}``."""
    p = {k: copy.deepcopy(config[k])
         for k in ("discovery", "register", "video", "volume", "tomography", "threshold", "mesh", "segment")}
    if "channel" in row:
        ch = row["channel"]
        p["volume"]["channel"] = _parse_list(ch, float) if "," in ch else ch
    if "threshold" in row:
        t = row["threshold"]
        p["threshold"]["value"] = t if t == "auto" else float(t)
    if "segment" in row:
        p["segment"]["method"] = row["segment"]
    if p["segment"]["method"] == "trained" and p["threshold"]["value"] == "auto":
        p["threshold"]["value"] = 128.0  # the volume is the fossil probability 0..255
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
    if "invert" in row:
        p["volume"]["invert"] = bool(row["invert"])
    if "flatten_sigma_px" in row:
        p["volume"]["flatten_sigma_px"] = float(row["flatten_sigma_px"])
    if "min_island_voxels" in row:
        p["mesh"]["min_island_voxels"] = float(row["min_island_voxels"])
    if "order" in row:
        p["discovery"]["order"] = row["order"]
    kind = row_input_kind(row)
    # photographs always have both (load_sheet); a tomographic input may take them from its header
    p["units"] = {k: float(row[k]) if k in row else None for k in PHOTO_SPACING_COLUMNS}
    p["tomo"] = None if kind is None else {"kind": kind, "raw_dir": str(row["raw_dir"]),
                                           "window": _parse_list(row["window"], float) if "window" in row else None}
    return p
