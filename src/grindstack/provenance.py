"""Provenance sidecars and code digests.

Every product (transforms, volume, mesh, video) gets a ``*.provenance.json`` next to it:
its input files with SHA-256 checksums, the parameters, the grindstack and library
versions, the Python version and the time. ``code_digest`` gives a short hash of the
algorithm modules a rule depends on, which the rules put into ``params:`` so that a
changed algorithm reruns what it produced (Snakemake itself only watches the script).
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import json
import platform
import re
from importlib import metadata
from pathlib import Path

from grindstack.io import write_json

__all__ = ["code_digest", "data_digest", "verify_provenance", "write_provenance"]

PACKAGES = (
    "numpy",
    "scipy",
    "scikit-image",
    "OpenImageIO",
    "pymeshlab",
    "fast-simplification",
    "bpy",
    "tifffile",
    "pynrrd",
    "imageio-ffmpeg",
    "snakemake",
)
SRC = Path(__file__).resolve().parent
#: the rule scripts of the workflow this package belongs to (the workflow imports its own src/)
SCRIPTS = SRC.parents[1] / "workflow" / "scripts"


_IMPORT_RE = re.compile(
    r"^[ \t]*from grindstack\.([\w.]+) import|^[ \t]*import grindstack\.([\w.]+)"
    r"|^[ \t]*from grindstack import (?:\(([^)]*)\)|([^\n]*))", re.M)


def _source(name: str) -> Path | None:
    """The source file of ``grindstack.<name>`` (``name`` dotted for a module of a stage
    package, ``register.fiducial``): its ``.py``, a package's ``__init__.py``, or the ``.c`` of
    a compiled extension (``_warp``), or None."""
    base = SRC.joinpath(*name.split("."))
    for path in (base.with_name(base.name + ".py"), base / "__init__.py", base.with_name(base.name + ".c")):
        if path.is_file():
            return path
    return None


def _parents(name: str) -> set[str]:
    """The packages Python imports before ``grindstack.<name>``: ``register`` for
    ``register.fiducial`` (a package's ``__init__`` runs first)."""
    parts = name.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


@functools.cache
def module_imports(name: str) -> frozenset[str]:
    """The grindstack modules that ``grindstack.<name>`` imports.

    Read from the module-level import statements of its source (a regular expression, not a
    parse: planning the workflow computes these for every rule, and imports inside
    functions are not allowed in the package, tests/test_layers.py), indented ones included
    (an optional compiled extension is imported in a ``try``). A compiled extension's C
    source imports nothing.
    """
    src = _source(name)
    if src is None or src.suffix != ".py":
        return frozenset()
    return frozenset((_text_imports(src.read_text("utf-8")) | _parents(name)) - {name})


def module_closure(*names: str) -> list[str]:
    """``names`` and every grindstack module they import, directly or not, sorted."""
    seen: set[str] = set()
    todo = list(names)
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo.extend(module_imports(name) - seen)
    return sorted(seen)


@functools.cache
def code_digest(*modules: str, script: str | None = None) -> str:
    """SHA-256 (first 16 hex digits) of the source of ``grindstack.<module>`` and of every
    grindstack module it imports (the import graph, :func:`module_closure`): a rule gives its
    stage module, and a changed helper anywhere below it reruns what the rule made (the C
    source of a compiled extension it imports included). ``script`` adds the rule's own
    script, ``workflow/scripts/<script>.py`` beside the package's ``src/``.

    Only names and file contents go in, never a path or a time: a project moved or cloned
    elsewhere (its ``results/`` and ``.snakemake/`` copied along) has the same digests. The
    workflow profiles turn Snakemake's own ``code`` trigger off (it compares the script's
    modification time, which a fresh clone resets), so this digest is what reruns a rule
    whose script changed."""
    h = hashlib.sha256()
    script_bytes = (SCRIPTS / f"{script}.py").read_bytes() if script is not None else b""
    for name in module_closure(*modules, *_text_imports(script_bytes.decode("utf-8"))):
        h.update(name.encode())
        h.update(_source(name).read_bytes())
    if script is not None:
        h.update(f"script {script}".encode())
        h.update(script_bytes)
    return h.hexdigest()[:16]


def _text_imports(text: str) -> set[str]:
    """The grindstack modules a source text imports (:data:`_IMPORT_RE`; a rule script's own
    imports, e.g. ``rulekit`` and ``provenance``, are part of the rule's code), dotted for the
    modules of a stage package, with the packages they lie in. A package imports its own
    modules by their full names (``from grindstack.register.fiducial import fit_edges``,
    tests/test_layers.py), so each is found here."""
    found = set()
    for module, imported, names_in_parens, names in _IMPORT_RE.findall(text):
        found.update((module, imported))
        for entry in (names_in_parens or names).split(","):  # from grindstack import x as y, z
            found.add(entry.split("#")[0].strip().split(" ")[0])
    found = {m for m in found if m and _source(m) is not None}
    return found | {p for m in found for p in _parents(m)}


def data_digest(*folders: str) -> str:
    """SHA-256 (first 16 hex digits) of every file under ``src/grindstack/<folder>`` (the
    package's data: the viewer page's template and script, the vendored three.js): a rule
    parameter, so a new page design rebuilds the pages."""
    h = hashlib.sha256()
    for folder in folders:
        for f in sorted(p for p in (SRC / folder).rglob("*") if p.is_file()):
            h.update(str(f.relative_to(SRC)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def output_target(path: str) -> str:
    """The Snakemake output a recorded output file belongs to: the file itself, or the
    ``.zarr`` store (a ``directory()`` output) it lies in: ``results/sp/volume/whole.ome.zarr``
    for ``results/sp/volume/whole.ome.zarr/.zattrs`` (``--forcerun`` takes outputs only)."""
    parts = Path(path).parts
    for i, part in enumerate(parts[:-1]):
        if part.endswith(".zarr"):
            return str(Path(*parts[: i + 1]))
    return str(path)


def verify_provenance(results: Path = Path("results"), *, workdir: Path = Path(".")) -> dict:
    """Compare the SHA-256 recorded for every input in the ``*.provenance.json`` files under
    ``results`` with the files as they are now (paths relative to ``workdir``, the
    workflow folder). Each file is read once however many products used it.

    Returns ``{"records": n, "files": n, "differ": [{"path", "status" ("changed" or
    "missing"), "recorded_in": [provenance files], "products": [their first outputs]}]}``.
    """
    results, workdir = Path(results), Path(workdir)
    now: dict[str, str | None] = {}
    differ: dict[str, dict] = {}
    records = sorted(results.rglob("*.provenance.json")) if results.is_dir() else []
    for prov in records:
        try:
            rec = json.loads(prov.read_text(encoding="utf-8"))
            inputs = [(str(i["path"]), str(i["sha256"])) for i in rec.get("inputs", [])]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            differ[str(prov)] = {"path": str(prov), "status": f"unreadable provenance ({exc})",
                                 "recorded_in": [str(prov)], "products": []}
            continue
        outs = [o.get("path") for o in rec.get("outputs", []) if isinstance(o, dict)]
        product = rec.get("product") or (output_target(outs[0]) if outs
                                          else str(prov).removesuffix(".provenance.json"))
        for path, sha in inputs:
            f = Path(path) if Path(path).is_absolute() else workdir / path
            if path not in now:
                now[path] = file_sha256(f) if f.is_file() else None
            if now[path] == sha:
                continue
            d = differ.setdefault(path, {"path": path, "status": "missing" if now[path] is None else "changed",
                                         "recorded_in": [], "products": []})
            d["recorded_in"].append(str(prov))
            if product not in d["products"]:
                d["products"].append(product)
    return {"records": len(records), "files": len(now), "differ": list(differ.values())}


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("grindstack",) + PACKAGES:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    return out


def _expand(paths) -> list[Path]:
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files.extend(sorted(q for q in p.rglob("*") if q.is_file() and not q.name.startswith(".")))
        elif p.is_file():
            files.append(p)
    return files


def write_provenance(path: Path, *, inputs, params: dict, outputs=(), extra: dict | None = None) -> dict:
    """Write the provenance sidecar ``path`` (JSON) and return its content.

    ``inputs`` and ``outputs`` are files or folders (folders are listed file by file);
    inputs get checksums, outputs their names and sizes. ``extra`` adds keys; ``product``
    among them names the output that ``verify`` tells the user to remake (default: the first
    output file, or the ``.zarr`` store it lies in, :func:`output_target`; another folder
    output is named this way).
    """
    record = {
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "host": platform.node(),
        "versions": versions(),
        "parameters": params,
        "inputs": [{"path": str(f), "sha256": file_sha256(f), "bytes": f.stat().st_size} for f in _expand(inputs)],
        "outputs": [{"path": str(f), "bytes": f.stat().st_size} for f in _expand(outputs)],
    }
    if extra:
        record.update(extra)
    write_json(path, record, indent=1, default=str)
    return record
