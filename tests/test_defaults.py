"""Every default of the configuration is written once: in ``workflow/schemas/config.schema.yaml``.

* Each config section has a dataclass in :mod:`grindstack.params` whose fields are exactly the
  section's keys, its defaults filled in from the schema (:func:`grindstack.params.from_schema`).
* No code writes a schema default a second time: a keyword default, a dataclass field, a
  module constant or a ``.get(key, default)`` whose name is a config key and whose value is
  that key's default (``contact_sheet_slices: int = 12``) fails, unless it is listed below
  with its reason. The list shrinks: an entry that is gone from the code fails too.
* ``config/config.yaml`` shows the defaults where it claims to: a key it sets is at its
  default, or ``config/README.md`` names the shipped value in its default cell
  (``(shipped config: `0.002`)``); a key it shows commented out (``# frames: 36``) shows the
  default. (``tests/test_schema.py`` checks the README's tables against the schema.)
"""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import pytest
import yaml

from grindstack import params as gp
from grindstack.config import validate_config
from grindstack.io import InputError
from grindstack.params.schema import from_schema, schema_defaults, section_schema

REPO = Path(__file__).resolve().parents[1]
SCHEMA = REPO / "workflow" / "schemas" / "config.schema.yaml"
CONFIG = REPO / "config" / "config.yaml"
README = REPO / "config" / "README.md"

#: config section (schema path) -> its dataclass
SECTIONS = {
    "qc": gp.QcParams,
    "discovery": gp.DiscoveryParams,
    "register": gp.RegisterParams,
    "scale": gp.ScaleParams,
    "video": gp.VideoParams,
    "volume": gp.VolumeParams,
    "tomography": gp.TomographyParams,
    "threshold": gp.ThresholdParams,
    "segment": gp.SegmentParams,
    "retouch": gp.RetouchParams,
    "viewer": gp.ViewerParams,
    "mesh": gp.MeshParams,
    "render": gp.RenderParams,
    "simulate.<*>": gp.SimulateParams,
    "assemblies.<*>": gp.AssemblyParams,
    "dissections.<*>.<*>": gp.DissectionParams,
}
#: the ``render`` keys of the virtual X-ray: XrayParams' fields, named without the prefix
XRAY_PREFIX = "xray_"
#: schema keys that are values, not sections (no dataclass)
NOT_SECTIONS = {"specimens"}

#: Names that match a config key and its default by coincidence: not that setting.
NOT_CONFIG = {
    "decimate_mesh.method": "the decimation backend ('auto': pymeshlab, else the fallback), not register.method",
    "block_origin_mm.get(xy_factor)": "a volume JSON's record of its average-down (absent: 1, not averaged down)",
    "block_origin_mm.get(z_factor)": "a volume JSON's record of its average-down (absent: 1, not averaged down)",
}

# ------------------------------------------------------------------ (1) one dataclass per section


def _default(field: dataclasses.Field):
    if field.default is not dataclasses.MISSING:
        return True, field.default
    if field.default_factory is not dataclasses.MISSING:
        return True, field.default_factory()
    return False, None


def test_every_config_section_has_its_dataclass():
    schema = yaml.safe_load(SCHEMA.read_text(encoding="utf-8"))
    sections = set(schema["properties"]) - NOT_SECTIONS
    named = {s.split(".")[0] for s in SECTIONS}
    assert sections == named, (sorted(sections - named), sorted(named - sections))
    for section, cls in SECTIONS.items():
        keys = set(section_schema(section)["properties"])
        fields = {f.name for f in dataclasses.fields(cls)}
        if section == "render":
            fields |= {XRAY_PREFIX + f for f in ("mode", "gamma", "colormap")}
            assert {f.name for f in dataclasses.fields(gp.XrayParams)} >= {"mode", "gamma", "colormap"}
        assert keys == fields, (cls.__name__, sorted(keys - fields), sorted(fields - keys))
        assert cls.section == section and dataclasses.fields(cls)


@pytest.mark.parametrize("section", sorted(SECTIONS))
def test_dataclass_defaults_are_the_schemas(section):
    """Left out, a key is what the workflow gets for it: the schema default (None where it
    has none and the key is optional; nothing where it is required)."""
    cls = SECTIONS[section]
    node = section_schema(section)
    for field in dataclasses.fields(cls):
        sub = node["properties"][field.name]
        has, value = _default(field)
        if "default" in sub:
            assert has and value == sub["default"] and type(value) is type(sub["default"]), (field.name, value)
        elif field.name in node.get("required", []):
            assert not has, field.name
        else:
            assert has and value is None, (field.name, value)


def test_the_filled_config_builds_every_dataclass():
    """validate_config fills the defaults in; every section then builds its dataclass with no
    key unknown or missing, and a section left out equals the dataclass's defaults."""
    minimal = {"specimens": "x.tsv",
               "simulate": {"s": {"seed": 1, "n_slices": 8, "height": 64, "width": 64, "pixel_size_um": 40,
                                  "slice_spacing_um": 40}},
               "dissections": {"sp": {"d": {}}},
               "assemblies": {"a": {"parts": [{"part": "p"}, {"part": "q"}]}}}
    cfg = validate_config(minimal, SCHEMA)
    for section, cls in SECTIONS.items():
        node = cfg
        for part in section.split("."):
            node = next(iter(node.values())) if part == "<*>" else node[part]
        values = {k: v for k, v in node.items() if not k.startswith(XRAY_PREFIX)} if section == "render" else node
        built = cls.from_dict(values)
        if section.count("<*>") == 0:
            assert built == cls(), section


def test_from_schema_refuses_a_class_that_differs_from_the_schema():
    with pytest.raises(TypeError, match=r"only in the schema \['raw'\]"):
        @from_schema("video")
        class Short(gp.StageParams):
            fps: float
            max_width: int
    with pytest.raises(TypeError, match=r"only in the class \['threads'\]"):
        @from_schema("qc")
        class Long(gp.StageParams):
            strict: bool
            threads: int
    assert schema_defaults("render", skip_prefix=XRAY_PREFIX)["samples"] == (True, None)
    assert schema_defaults("simulate.<*>")["seed"] == (False, None)


def test_the_dataclasses_are_frozen_and_name_their_section():
    with pytest.raises(dataclasses.FrozenInstanceError):
        gp.VideoParams().fps = 1
    with pytest.raises(InputError, match="config section 'viewer'"):
        gp.ViewerParams.from_dict({"max_face": 1})


# ------------------------------------------------------------------ (2) no second copy in code


def _schema_defaults() -> dict[str, list[tuple[str, object]]]:
    """``{key name: [(schema path, default), ...]}`` of every key with a default (not mappings);
    the X-ray's keys also under XrayParams' field names."""
    root = yaml.safe_load(SCHEMA.read_text(encoding="utf-8"))
    out: dict[str, list] = {}

    def walk(node, prefix):
        if "$ref" in node:
            node = root["definitions"][node["$ref"].split("/")[-1]]
        for key, sub in node.get("properties", {}).items():
            path = f"{prefix}.{key}" if prefix else key
            if "default" in sub and not isinstance(sub["default"], dict):
                out.setdefault(key, []).append((path, sub["default"]))
                if key.startswith(XRAY_PREFIX):
                    out.setdefault(key[len(XRAY_PREFIX):], []).append((path, sub["default"]))
            walk(sub, path)
        if isinstance(node.get("additionalProperties"), dict):
            walk(node["additionalProperties"], f"{prefix}.<*>")
        if isinstance(node.get("items"), dict):
            walk(node["items"], f"{prefix}[]")

    walk(root, "")
    return out


def _same(a, b) -> bool:
    """Equal as configuration values: 0 and 0.0 are, true and 1 are not."""
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _literal(node):
    try:
        return True, ast.literal_eval(node)
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        return False, None


def _candidates(tree: ast.Module):
    """(name as listed, key name, value node) of every default written in a module: keyword
    defaults, class-body fields, UPPER_CASE module constants (key: the end of the name),
    ``.get("key", default)`` calls."""
    def visit(node, qual):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                q = f"{qual}.{child.name}" if qual else child.name
                a = child.args
                pos = a.posonlyargs + a.args
                for arg, d in [*zip(pos[len(pos) - len(a.defaults):], a.defaults, strict=True),
                               *[(x, d) for x, d in zip(a.kwonlyargs, a.kw_defaults, strict=True) if d is not None]]:
                    yield f"{q}.{arg.arg}", arg.arg, d
                yield from visit(child, q)
            elif isinstance(child, ast.ClassDef):
                q = f"{qual}.{child.name}" if qual else child.name
                for b in child.body:
                    if isinstance(b, ast.AnnAssign) and isinstance(b.target, ast.Name) and b.value is not None:
                        yield f"{q}.{b.target.id}", b.target.id, b.value
                yield from visit(child, q)
            else:
                if (isinstance(child, ast.Call) and isinstance(child.func, ast.Attribute) and child.func.attr == "get"
                        and len(child.args) == 2 and isinstance(child.args[0], ast.Constant)
                        and isinstance(child.args[0].value, str)):
                    key = child.args[0].value
                    yield f"{qual}.get({key})", key, child.args[1]
                if (not qual and isinstance(child, ast.Assign) and len(child.targets) == 1
                        and isinstance(child.targets[0], ast.Name) and child.targets[0].id.isupper()):
                    name = child.targets[0].id
                    yield name, name.lower(), child.value
                yield from visit(child, qual)

    yield from visit(tree, "")


def second_copies(tree: ast.Module, defaults: dict) -> dict[str, list[str]]:
    """``{listed name: [schema paths]}`` of every default of ``defaults`` written again in ``tree``."""
    found = {}
    for listed, key, value in _candidates(tree):
        ok, v = _literal(value)
        if not ok:
            continue
        constant = listed.isupper()
        names = [k for k in defaults if key.endswith("_" + k)] if constant else [key] if key in defaults else []
        hits = [path for k in names for path, d in defaults[k] if _same(v, d)]
        if hits:
            found[listed] = hits
    return found


def _code_files() -> list[Path]:
    files = [*sorted((REPO / "src" / "grindstack").rglob("*.py")), *sorted((REPO / "workflow" / "scripts").glob("*.py"))]
    return [f for f in files if "vendor" not in f.parts]


def test_no_default_is_written_a_second_time():
    defaults = _schema_defaults()
    found: dict[str, tuple[str, list[str]]] = {}
    for path in _code_files():
        for listed, hits in second_copies(ast.parse(path.read_text(encoding="utf-8")), defaults).items():
            found[listed] = (str(path.relative_to(REPO)), hits)
    new = {k: v for k, v in found.items() if k not in NOT_CONFIG}
    assert not new, ("defaults written again in code (the schema holds them: make the argument required, take the "
                     "section's dataclass from grindstack.params, or read its field):\n"
                     + "\n".join(f"  {f}: {k} repeats {', '.join(h)}" for k, (f, h) in sorted(new.items())))
    gone = sorted(set(NOT_CONFIG) - set(found))
    assert not gone, f"tests/test_defaults.py lists defaults the code no longer repeats; remove them: {gone}"


def test_the_second_copy_check_finds_each_kind():
    defaults = _schema_defaults()
    code = ("MAX_FACES_DEFAULT = 1\nDEFAULT_MAX_FACES = 300_000\n"
            "def f(img, contact_sheet_slices=12, *, fps=24, trees: int = 14):\n    return cfg.get('raw', False)\n"
            "class C:\n    jpeg_quality: int = 80\n    def m(self, mode='fossil'):\n        pass\n")
    got = second_copies(ast.parse(code), defaults)
    assert got == {"DEFAULT_MAX_FACES": ["viewer.max_faces"], "f.contact_sheet_slices": ["threshold.contact_sheet_slices"],
                   "f.trees": ["segment.trees"], "f.get(raw)": ["video.raw"], "C.jpeg_quality": ["viewer.jpeg_quality"],
                   "C.m.mode": ["render.xray_mode"]}, got


# ------------------------------------------------------------------ (3) config.yaml and README


def _flat(inst, node, root, prefix=""):
    """``(schema path, value, schema node)`` of every leaf value set in a config instance."""
    node = root["definitions"][node["$ref"].split("/")[-1]] if "$ref" in node else node
    props, extra = node.get("properties", {}), node.get("additionalProperties")
    for name, value in inst.items():
        sub = props.get(name, extra if isinstance(extra, dict) else None)
        assert sub is not None, f"config/config.yaml: {prefix}{name} is not a schema key"
        path = f"{prefix}{name}" if name in props else f"{prefix}<*>"
        if isinstance(value, dict) and (sub.get("type") == "object" or "$ref" in sub):
            yield from _flat(value, sub, root, path + ".")
        else:
            yield path, value, sub


def _shipped_cells() -> dict[str, object]:
    """README's ``(shipped config: `v`)`` default cells: ``{key: v}``."""
    out = {}
    for line in README.read_text(encoding="utf-8").splitlines():
        m = re.match(r"\| `([^`]+)` \| [^|]*\(shipped config: `([^`]*)`\)", line)
        if m:
            out[m.group(1)] = yaml.safe_load(m.group(2))
    return out


def config_disagreements(config_text: str, shipped: dict) -> list[str]:
    """What a config file says against the schema defaults: a key set away from its default
    that ``shipped`` (the README) does not name, a README "shipped" value the file does not
    set, and a commented-out ``key: value`` that is not the default."""
    root = yaml.safe_load(SCHEMA.read_text(encoding="utf-8"))
    wrong, seen = [], set()
    for path, value, sub in _flat(yaml.safe_load(config_text), root, root):
        if "default" not in sub:
            continue
        seen.add(path)
        if path in shipped:
            if not _same(value, shipped[path]):
                wrong.append(f"{path}: config.yaml sets {value!r}, README says the shipped config has {shipped[path]!r}")
        elif not _same(value, sub["default"]):
            wrong.append(f"{path}: config.yaml sets {value!r}, the default is {sub['default']!r} (set the default, or "
                         "say in config/README.md's default cell: (shipped config: `value`))")
    wrong += [f"{p}: README names a shipped value the config does not set" for p in shipped if p not in seen]
    section = None
    for line in config_text.splitlines():
        if re.match(r"[a-z_]+:", line):
            section = line.split(":")[0]
        m = re.match(r"\s+#\s*([a-z_]+):\s*([^#]+?)\s*(#.*)?$", line)
        if m and section in root["properties"]:
            node = root["properties"][section].get("properties", {})
            key, text = m.group(1), m.group(2)
            if key in node and "default" in node[key] and not _same(yaml.safe_load(text), node[key]["default"]):
                wrong.append(f"{section}.{key}: config.yaml shows '# {key}: {text}', the default is "
                             f"{node[key]['default']!r}")
    return wrong


def test_config_yaml_shows_the_defaults_it_claims():
    wrong = config_disagreements(CONFIG.read_text(encoding="utf-8"), _shipped_cells())
    assert not wrong, "config/config.yaml disagrees with the schema's defaults:\n" + "\n".join(wrong)


def test_the_config_check_can_fail():
    text = ("specimens: x.tsv\nthreshold:\n  contact_sheet_slices: 14\nmesh:\n  min_island_fraction: 0.002\n"
            "render:\n  # frames: 30   # frames per turn\n  # samples: 16\n")
    wrong = config_disagreements(text, {"mesh.min_island_fraction": 0.002, "video.fps": 10})
    assert len(wrong) == 3, wrong
    assert "threshold.contact_sheet_slices" in wrong[0] and "video.fps" in wrong[1] and "render.frames" in wrong[2]
    assert config_disagreements("specimens: x.tsv\nthreshold:\n  contact_sheet_slices: 12\n", {}) == []
    assert _shipped_cells()["mesh.min_island_fraction"] == 0.002
