"""The package's layers (README "Layout"): every module imports only from its own layer or the
ones below, there is no import cycle, imports are absolute and at module top, and each rule's
``code_digest`` covers every module its stage imports."""

import ast
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from grindstack.provenance import _source, code_digest, module_closure, module_imports

SRC = Path(__file__).resolve().parents[1] / "src" / "grindstack"

#: bottom to top; a module may import from its own layer and the layers below it
LAYERS = [
    ("files", {"io", "tomo", "omezarr"}),
    ("foundations", {"params", "geometry", "imaging", "glyphs", "framing", "palette", "pagetext", "qc", "provenance", "config",
                     "interpolate", "layout"}),
    ("mesh files", {"meshio"}),
    ("stages", {"register", "video", "retouch", "segment", "volume", "tomo_volume", "pieces", "mesh", "assemble",
                "simulate", "suggest"}),
    ("outputs", {"render", "xray", "viewer", "fidelity"}),
    ("workflow", {"project", "rulekit", "__main__"}),
]
RANK = {m: i for i, (_, mods) in enumerate(LAYERS) for m in mods}
#: no source file of the package is longer than this (a stage too wide becomes a package of
#: modules along its sections, e.g. ``grindstack/register/{fiducial,warp,...}.py``)
MAX_MODULE_LINES = 800

#: Third-party modules that may be imported inside functions, each for a reason that holds
#: whatever the code around it does; every other import is at the module top:
#: - bpy, mathutils: Blender starts with its module; only the render child process needs it;
#: - pymeshlab: it must load after bpy in the render process (their Embree builds clash), and
#:   the renderer imports meshio for its PLY reader;
#: - pydicom, nibabel: the tomographic readers, on first use only: the workflow's planning
#:   imports grindstack.tomo for its header probe, and they would add ~0.5 s to every dry run;
#: - scipy (scipy.ndimage in grindstack.tomo's gantry-tilt correction): the same, ~0.4 s;
#:   scipy.optimize and scipy.sparse in grindstack.interpolate (~0.5 s): only a mask
#:   interpolated between two key masks needs them, every volume slab job imports the module;
#: - matplotlib in palette.xray_colormap_lut: planning checks render.xray_colormap, and the
#:   default (grey) needs no colormap table; in register.reports: of the registration's jobs
#:   only the plan draws (drift.png, residual.png), and every job imports the package;
#: - skimage (skimage.filters.window in register.intensity): it imports scipy.signal and
#:   scipy.stats (~1.6 s at start-up), and only intensity registration needs the window;
#:   skimage.segmentation in retouch._inner_boundary: only the retouch templates draw outlines,
#:   every volume slab job and the workflow's planning import retouch (~0.3 s);
#: - matplotlib in volume.figures: of the volume's jobs only the threshold draws;
#: - sklearn (its ensembles, ~1.5 s) in segment.make_classifier, and joblib (~0.1 s) in
#:   segment.write_model / read_model: the volume stage imports segment for its trained
#:   specimens, and every slab job of the others would pay for them;
#: - ome_zarr in omezarr.OmeZarrWriter._finish: it imports its classes, pydantic models,
#:   dask and networkx (~2 s of CPU), only to write a finished volume's multiscales
#:   metadata, while every volume slab, mesh and X-ray job imports grindstack.omezarr.
LAZY_OK = {"bpy", "mathutils", "pymeshlab", "pydicom", "nibabel", "scipy", "matplotlib", "skimage", "sklearn",
           "joblib", "ome_zarr"}


def _modules() -> list[str]:
    """Every module of the package, dotted inside a stage package (``register.fiducial``;
    ``register`` is the package's ``__init__``)."""
    names = []
    for path in sorted(SRC.rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        if parts == ("__init__",) or "vendor" in parts:
            continue
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    assert len(names) > 15
    return names


def _top(module: str) -> str:
    return module.split(".")[0]


def _path(module: str) -> Path:
    base = SRC.joinpath(*module.split("."))
    return base / "__init__.py" if base.is_dir() else base.with_name(base.name + ".py")


def _tree(module: str) -> ast.Module:
    return ast.parse(_path(module).read_text(encoding="utf-8"))


def _top_level() -> list[str]:
    """The package's stages and helpers as the rest of the code sees them: its top-level
    modules and packages."""
    return sorted({_top(m) for m in _modules()})


def _declared_api(module: str) -> list[str] | None:
    """The literal ``__all__`` of a top-level module or package, or None."""
    for n in _tree(module).body:
        if isinstance(n, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in n.targets):
            return list(ast.literal_eval(n.value))
    return None


def test_every_module_has_a_layer():
    missing = [m for m in _top_level() if m not in RANK]
    assert not missing, f"add these modules to a layer in tests/test_layers.py and the README: {missing}"


def test_no_upward_import():
    upward = [(m, dep) for m in _modules() for dep in sorted(module_imports(m))
              if RANK.get(_top(dep), -1) > RANK.get(_top(m), len(LAYERS))]
    assert not upward, "upward imports (module -> a module of a higher layer): " + ", ".join(
        f"{m} -> {d}" for m, d in upward)


def test_no_module_longer_than_800_lines():
    long = {m: n for m in _modules() if (n := len(_path(m).read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines (split them along their sections into a package): {long}"


def test_every_stage_declares_its_api():
    """Each top-level module and package says which names are its API (``__all__``), and
    every name it lists exists."""
    missing, absent = [], []
    for m in _top_level():
        if m.startswith("_"):
            continue
        api = _declared_api(m)
        if api is None:
            missing.append(m)
            continue
        defined = _defined_names(_tree(m))
        absent += [f"{m}.{name}" for name in api if name not in defined]
    assert not missing, f"modules without __all__: {missing}"
    assert not absent, f"__all__ names that are not defined or imported there: {absent}"


def _defined_names(tree: ast.Module) -> set[str]:
    names = set()
    for n in tree.body:
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(n.name)
        elif isinstance(n, ast.Assign | ast.AnnAssign):
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target]):
                names.update(x.id for x in ast.walk(t) if isinstance(x, ast.Name))
        elif isinstance(n, ast.ImportFrom | ast.Import):
            names.update((a.asname or a.name).split(".")[0] for a in n.names)
        elif isinstance(n, ast.Try | ast.If):
            names |= _defined_names(ast.Module(body=n.body + getattr(n, "orelse", []) +
                                               [h for x in getattr(n, "handlers", []) for h in x.body],
                                               type_ignores=[]))
    return names


def _api_uses(tree: ast.Module, own: str | None) -> list[tuple[str, str, int]]:
    """``(module, name, line)`` for every name this file takes from another grindstack
    module: ``from grindstack.x import name`` and ``from grindstack import x as X`` ... ``X.name``."""
    uses, aliases = [], {}
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("grindstack."):
            target = n.module.split(".", 1)[1]
            if _top(target) != own:
                uses += [(target, a.name, n.lineno) for a in n.names]
        elif isinstance(n, ast.ImportFrom) and n.module == "grindstack":
            aliases.update({a.asname or a.name: a.name for a in n.names if _top(a.name) != own})
    for n in ast.walk(tree):
        if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in aliases:
            uses.append((aliases[n.value.id], n.attr, n.lineno))
    return uses


def test_stages_use_each_others_api_only():
    """A module (or rule script) outside a stage takes only the names that stage lists in
    ``__all__``, and only from the stage itself, never from one of its inner modules."""
    files = [(m, _tree(m), _top(m)) for m in _modules()]
    files += [(f"workflow/scripts/{p.name}", ast.parse(p.read_text(encoding="utf-8")), None)
              for p in sorted(SCRIPTS.glob("*.py"))]
    for smk in [RULES.parents[1] / "Snakefile", *sorted(RULES.glob("*.smk"))]:  # their import lines
        lines = [ln for ln in smk.read_text(encoding="utf-8").splitlines() if ln.startswith(("from grindstack", "import grindstack"))]
        files.append((str(smk.relative_to(RULES.parents[1])), ast.parse("\n".join(lines)), None))
    apis = {m: _declared_api(m) for m in _top_level() if not m.startswith("_")}
    wrong = []
    for where, tree, own in files:
        for target, name, line in _api_uses(tree, own):
            if target != _top(target):
                wrong.append(f"{where}:{line} imports from grindstack.{target} (a stage's inner module): "
                             f"take {name} from grindstack.{_top(target)}")
            elif target in apis and apis[target] is not None and name not in apis[target]:
                wrong.append(f"{where}:{line} uses grindstack.{target}.{name}, which is not in its __all__")
    assert not wrong, "\n".join(wrong)


def _top_imports(top: str) -> set[str]:
    """The top-level modules and packages that the modules of ``top`` import (a package's
    modules import each other and their ``__init__``: that is not a cycle between stages)."""
    return {_top(d) for m in _modules() if _top(m) == top for d in module_imports(m)} - {top}


def _cycle_from(start: str) -> list[str] | None:
    path, on_path = [], set()

    def visit(m):
        if m in on_path:
            return path[path.index(m):] + [m]
        on_path.add(m)
        path.append(m)
        for dep in sorted(module_imports(m) if m not in _top_level() else _top_imports(m)):
            found = visit(dep)
            if found:
                return found
        path.pop()
        on_path.discard(m)
        return None

    return visit(start)


def test_no_import_cycle():
    cycles = [c for m in _top_level() if (c := _cycle_from(m))]
    assert not cycles, f"import cycle: {' -> '.join(cycles[0])}"


def test_the_cycle_finder_finds_a_cycle(monkeypatch):
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}}
    monkeypatch.setattr(sys.modules[__name__], "module_imports", lambda m: graph.get(m, set()))
    assert _cycle_from("a") == ["a", "b", "c", "a"]


@pytest.mark.parametrize("module", _modules())
def test_imports_are_absolute_and_at_module_top(module):
    tree = _tree(module)
    relative = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level > 0]
    assert not relative, f"{module}: relative imports on lines {relative}: write `from grindstack.x import y`"
    inner = []
    for fn in ast.walk(tree):
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            for n in ast.walk(fn):
                if isinstance(n, ast.Import | ast.ImportFrom):
                    names = [n.module] if isinstance(n, ast.ImportFrom) else [a.name for a in n.names]
                    if any(str(x).split(".")[0] not in LAZY_OK for x in names):
                        inner.append((fn.name, n.lineno))
    assert not inner, f"{module}: imports inside functions (move them to the top): {inner}"


def test_no_function_longer_than_60_lines():
    long = []
    for m in _modules():
        for n in ast.walk(_tree(m)):
            if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef) and n.end_lineno - n.lineno + 1 > 60:
                long.append(f"{m}.{n.name} ({n.end_lineno - n.lineno + 1})")
    assert not long, "functions over 60 lines: " + ", ".join(long)


def _forget_digests():
    code_digest.cache_clear()
    module_imports.cache_clear()


def test_code_digest_follows_the_import_graph(tmp_path, monkeypatch):
    assert {"register", "geometry", "imaging", "io", "qc"} <= set(module_closure("register"))
    assert "render" not in module_closure("register")
    # a change to a module deep below a stage changes that stage's digest, not another's
    fake = tmp_path / "grindstack"
    shutil.copytree(SRC, fake, ignore=shutil.ignore_patterns("__pycache__", "*.so", "vendor"))
    (fake / "top.py").write_text("from grindstack.volume import build_volume\n")
    (fake / "other.py").write_text("import numpy\n")
    monkeypatch.setattr("grindstack.provenance.SRC", fake)
    _forget_digests()
    before = code_digest("top"), code_digest("other")
    with open(_source("io"), "a", encoding="utf-8") as fh:  # io.py, or io/__init__.py of a package
        fh.write("\n# changed\n")
    _forget_digests()  # the digests are cached per process (a workflow's files do not change mid-run)
    after = code_digest("top"), code_digest("other")
    _forget_digests()
    assert before[0] != after[0] and before[1] == after[1]


def test_code_digest_covers_the_modules_a_rule_script_imports(tmp_path, monkeypatch):
    """A rule's script imports helpers of its own (rulekit, provenance): an edit of one of
    them reruns the rule, as Snakemake's own code trigger (turned off) no longer does."""
    fake, scripts = tmp_path / "grindstack", tmp_path / "scripts"
    fake.mkdir()
    scripts.mkdir()
    (fake / "top.py").write_text("import numpy\n")
    (fake / "helper.py").write_text("X = 1\n")
    (scripts / "rule.py").write_text("from grindstack.helper import X\nfrom grindstack import top\n")
    monkeypatch.setattr("grindstack.provenance.SRC", fake)
    monkeypatch.setattr("grindstack.provenance.SCRIPTS", scripts)
    _forget_digests()
    before, plain = code_digest("top", script="rule"), code_digest("top")
    (fake / "helper.py").write_text("X = 2\n")
    _forget_digests()
    after, plain_after = code_digest("top", script="rule"), code_digest("top")
    _forget_digests()
    assert before != after and plain == plain_after


def test_code_digest_covers_the_c_source_of_the_warp_kernel(tmp_path, monkeypatch):
    """Registration imports the compiled kernel (in a try): an edit of _warp.c reruns it."""
    assert "_warp" in module_closure("register")
    fake = tmp_path / "grindstack"
    fake.mkdir()
    (fake / "_warp.c").write_text((SRC / "_warp.c").read_text(encoding="utf-8"), encoding="utf-8")
    (fake / "top.py").write_text("try:\n    from grindstack import _warp\nexcept ImportError:\n    _warp = None\n")
    monkeypatch.setattr("grindstack.provenance.SRC", fake)
    _forget_digests()
    before = code_digest("top")
    with open(fake / "_warp.c", "a", encoding="utf-8") as fh:
        fh.write("\n/* changed */\n")
    _forget_digests()
    after = code_digest("top")
    _forget_digests()
    assert module_closure("top") == ["_warp", "top"] and before != after


def _source_copy(root: Path) -> Path:
    """The package's sources and the rule scripts, copied under ``root`` as a clone has them."""
    (root / "src").mkdir(parents=True)
    shutil.copytree(SRC, root / "src" / "grindstack", ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    shutil.copytree(SRC.parents[1] / "workflow" / "scripts", root / "workflow" / "scripts")
    return root


_DIGESTS = """
import json, sys
from pathlib import Path
from grindstack import provenance as p
def digest():
    p.code_digest.cache_clear(); p.module_imports.cache_clear()
    return p.code_digest("register", script="register_datum")
out = {"src": str(p.SRC), "digest": digest()}
if sys.argv[1:] == ["edit"]:
    with open(p.SRC / "geometry.py", "a") as fh:
        fh.write("# changed\\n")
    out["module_edited"] = digest()
    with open(p.SCRIPTS / "register_datum.py", "a") as fh:
        fh.write("# changed\\n")
    out["script_edited"] = digest()
print(json.dumps(out))
"""


def test_code_digest_is_the_same_from_a_copy_elsewhere_and_follows_its_edits(tmp_path):
    """A clone at another path (results/ and .snakemake/ copied along) must not rerun: the
    digest of the copy that is imported depends on contents only, and still changes with them."""
    runs = {}
    for name, root, args in (("a", tmp_path / "a", []), ("b", tmp_path / "deeper" / "b c", ["edit"])):
        src = _source_copy(root) / "src"
        r = subprocess.run([sys.executable, "-c", _DIGESTS, *args], capture_output=True, text=True,
                           env=dict(os.environ, PYTHONPATH=str(src)), cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        runs[name] = json.loads(r.stdout)
        assert runs[name]["src"] == str(src / "grindstack")  # the copy itself was imported
    assert runs["a"]["digest"] == runs["b"]["digest"] == code_digest("register", script="register_datum")
    assert len({runs["b"]["digest"], runs["b"]["module_edited"], runs["b"]["script_edited"]}) == 3


def _imports_by_parsing(module: str) -> set[str]:
    found = set()
    for n in ast.walk(_tree(module)):
        if isinstance(n, ast.ImportFrom) and n.module and n.module.split(".")[0] == "grindstack":
            parts = n.module.split(".")
            found.update([".".join(parts[1:])] if len(parts) > 1 else [a.name for a in n.names])
        elif isinstance(n, ast.Import):
            found.update(a.name.split(".", 1)[1] for a in n.names if a.name.startswith("grindstack."))
    parts = module.split(".")
    found |= {".".join(parts[:i]) for i in range(1, len(parts))}  # a package's __init__ runs first
    found |= {".".join(m.split(".")[:i]) for m in set(found) for i in range(1, len(m.split(".")))}
    return {m for m in found if m != module and (_path(m).is_file() or (SRC / f"{m}.c").is_file())}


def test_the_fast_import_reader_agrees_with_a_full_parse():
    """module_imports reads import lines with a regular expression (planning is faster so);
    it must find exactly what Python's parser finds, in every module."""
    modules = _modules()
    assert sum(len(_imports_by_parsing(m)) for m in modules) > 40
    assert {m: set(module_imports(m)) for m in modules} == {m: _imports_by_parsing(m) for m in modules}


RULES = Path(__file__).resolve().parents[1] / "workflow" / "rules"
SCRIPTS = RULES.parent / "scripts"


def _rules_with_digest_and_script() -> list[tuple[str, str, str]]:
    """``(rule, digest module, script)`` of every rule that has both; the digest covers that
    script too (``code_digest(module, script=...)``)."""
    found, wrong = [], []
    for smk in sorted(RULES.glob("*.smk")):
        for block in re.split(r"^rule ", smk.read_text(encoding="utf-8"), flags=re.M)[1:]:
            digest = re.search(r'code=code_digest\("(\w+)"(?:, script="(\w+)")?\)', block)
            script = re.search(r'"\.\./scripts/(\w+)\.py"', block)
            if digest and script:
                found.append((block.split(":")[0], digest.group(1), script.group(1)))
                if digest.group(2) != script.group(1):
                    wrong.append(f"{block.split(':')[0]}: code_digest(script={digest.group(2)!r}), runs {script.group(1)}")
            elif script:
                wrong.append(f"{block.split(':')[0]}: runs {script.group(1)}.py without a code_digest parameter")
    assert not wrong, "each rule's code parameter must cover its own script (no Snakemake code trigger): " + \
        "; ".join(wrong)
    return found


def test_each_rule_digest_covers_the_modules_its_script_uses():
    """A rule reruns when the code it runs changes: its code_digest module, with everything
    that imports, includes every grindstack module its script imports."""
    rules = _rules_with_digest_and_script()
    assert len(rules) > 20
    missing = []
    for rule, digest, script in rules:
        text = (SCRIPTS / f"{script}.py").read_text(encoding="utf-8")
        used = set(re.findall(r"^from grindstack\.(\w+) import", text, re.M)) - {"rulekit", "provenance"}
        lacking = used - set(module_closure(digest))
        if lacking:
            missing.append(f"{rule} ({script}.py): {sorted(lacking)} not in code_digest({digest!r})")
    assert not missing, missing
