"""Where the products lie (grindstack.layout): the rule files take their paths from it (at
most a few typed by hand), every product is an output of the rule the docs name, and the
docs' table of products is the one the module writes."""

import io
import re
import tokenize
from pathlib import Path

from grindstack import layout

REPO = Path(__file__).resolve().parents[1]
WORKFLOW_FILES = [REPO / "Snakefile", *sorted((REPO / "workflow").rglob("*.smk")),
                  *sorted((REPO / "workflow").rglob("*.py"))]
#: the issue's bar (#30): at most this many output paths typed by hand in the workflow
MAX_TYPED_PATHS = 10
TYPED = re.compile(r"(?<![\w.])results/|\{RES\}")


def _strings(text: str) -> list[str]:
    """The string literals (f-strings whole) of a rule file or script, without the bare
    strings that make a statement of their own (docstrings) and without comments."""
    lines = text.splitlines(keepends=True)
    starts = [0]
    for ln in lines:
        starts.append(starts[-1] + len(ln))

    def source(start, end):
        return text[starts[start[0] - 1] + start[1]: starts[end[0] - 1] + end[1]]

    out, fstring_start, line_tokens = [], None, []
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type in (tokenize.NEWLINE, tokenize.NL, tokenize.ENDMARKER):
            code = [t for t in line_tokens if t[0] != "comment"]
            if not (len(code) == 1 and code[0][0] == "string"):  # a docstring: prose, not a path
                out += [s for kind, s in code if kind == "string"]
            line_tokens = []
        elif tok.type == getattr(tokenize, "FSTRING_START", -1):
            fstring_start = fstring_start or tok.start
        elif tok.type == getattr(tokenize, "FSTRING_END", -1):
            line_tokens.append(("string", source(fstring_start, tok.end)))
            fstring_start = None
        elif fstring_start is None and tok.type == tokenize.STRING:
            line_tokens.append(("string", tok.string))
        elif fstring_start is None and tok.type not in (tokenize.INDENT, tokenize.DEDENT, tokenize.COMMENT):
            line_tokens.append(("code", tok.string))
    return out


def typed_paths(text: str) -> list[str]:
    """The strings of a workflow file that spell an output path by hand (``results/...`` or
    ``{RES}/...``) instead of taking it from :mod:`grindstack.layout`."""
    return [s for s in _strings(text) if TYPED.search(s)]


def test_the_counter_counts_paths_in_code_only():
    text = ('# results/a.txt in a comment\n'
            'rule x:\n'
            '    """Written to results/, never into retouch/."""\n'
            '    output:\n'
            '        a=f"{RES}/{{specimen}}/a.txt",\n'
            '        b="results/b.txt",  # results/ again\n'
            '        c=layout.crop(),\n'
            '        d=lambda wc: f"x/{wc.specimen}" + "results/",\n')
    assert typed_paths(text) == ['f"{RES}/{{specimen}}/a.txt"', '"results/b.txt"', '"results/"']


def test_at_most_ten_output_paths_are_typed_by_hand_in_the_workflow():
    found = [f"{p.relative_to(REPO)}: {s}" for p in WORKFLOW_FILES
             for s in typed_paths(p.read_text(encoding="utf-8"))]
    assert len(found) <= MAX_TYPED_PATHS, (
        f"{len(found)} paths typed by hand in the workflow (at most {MAX_TYPED_PATHS}); take them from "
        "grindstack.layout (add a function there for a new product):\n" + "\n".join(found))


def _rule_outputs() -> dict[str, set[str]]:
    """``{layout function: {rules whose output: section calls it}}`` from the rule files."""
    made: dict[str, set[str]] = {}
    for smk in sorted((REPO / "workflow" / "rules").glob("*.smk")):
        for block in re.split(r"^rule ", smk.read_text(encoding="utf-8"), flags=re.M)[1:]:
            rule = block.split(":")[0]
            section = re.search(r"^    output:\n(.*?)(?=^    \w+:)", block, re.M | re.S)
            for fn in re.findall(r"layout\.(\w+)\(", section.group(1) if section else ""):
                made.setdefault(fn, set()).add(rule)
    return made


def test_every_product_is_an_output_of_the_rules_the_docs_name():
    made = _rule_outputs()
    documented = {fn.__name__: set(rule.split(", ")) for fn, rule, _ in layout.PRODUCTS}
    helpers = {"provenance", "log", "benchmark"}
    assert len(documented) > 40
    assert {fn: made.get(fn, set()) for fn in documented} == documented
    assert set(made) - helpers <= set(documented), "outputs from layout functions not in layout.PRODUCTS"


def test_every_product_has_its_own_path_and_only_known_wildcards():
    paths = [fn() for fn, _, _ in layout.PRODUCTS]
    assert len(set(paths)) == len(paths)
    assert all(p.startswith(layout.RES + "/") for p in paths)
    wildcards = {w for p in paths for w in re.findall(r"\{(\w+)\}", p)}
    assert wildcards == {"specimen", "recon", "slab", "sim", "assembly"}
    assert [n for n in layout.__all__ if not hasattr(layout, n)] == []


def test_paths_of_one_specimen_and_their_provenance_records():
    assert layout.volume("p", "whole") == "results/p/volume/whole.ome.zarr"
    assert layout.volume() == "results/{specimen}/volume/{recon}.ome.zarr"
    assert layout.mesh("p", "head", fmt="glb") == "results/p/mesh/head.glb"
    assert layout.provenance(layout.volume("p", "head")) == "results/p/volume/head.provenance.json"
    assert layout.provenance(layout.simulated()) == "results/simulated/{sim}.provenance.json"
    assert layout.provenance(layout.turntable("p", "whole")) == "results/p/render/whole_turntable.provenance.json"
    assert layout.registration_provenance("p") == "results/p/registered/transforms.provenance.json"
    assert layout.log("mesh/{specimen}/{recon}") == "results/logs/mesh/{specimen}/{recon}.log"
    assert layout.benchmark("qc/report") == "results/benchmarks/qc/report.tsv"
    assert layout.qc_failed("p", "mesh_whole") == "results/p/qc/failed/mesh_whole"


def test_the_products_table_in_the_docs_is_current():
    committed = (REPO / "docs" / "products.md").read_text(encoding="utf-8")
    assert committed == layout.products_table(), (
        "docs/products.md is stale: run `python -m grindstack.layout > docs/products.md` (PYTHONPATH=src)")
    assert "docs/products.md" in (REPO / "README.md").read_text(encoding="utf-8")
