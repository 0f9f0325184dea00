# Shared set-up: config and sheet validation, wildcard constraints, input functions and
# resource estimates computed from each specimen's real size.
import functools
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(workflow.basedir) / "src"))

from grindstack import config as gcfg  # noqa: E402
from grindstack import io as gio  # noqa: E402
from grindstack.provenance import code_digest  # noqa: E402
from grindstack.render import PRESETS  # noqa: E402
from grindstack.retouch import MASK_SUFFIXES  # noqa: E402

SCHEMAS = Path(workflow.basedir) / "workflow" / "schemas"
RES = "results"


def _fail(e):
    # A one-line error naming the file/row and the fix, before any job runs.
    sys.stderr.write(f"grindstack: {e}\n")
    raise SystemExit(1)


try:
    config.update(gcfg.validate_config(config, SCHEMAS / "config.schema.yaml"))
    SPECIMENS = gcfg.load_sheet(config["specimens"], SCHEMAS / "specimens.schema.yaml")
except gio.InputError as e:
    _fail(e)

PARAMS = {sp: gcfg.specimen_params(config, row) for sp, row in SPECIMENS.items()}


def simulated_source(sp):
    """Name of the `simulate` entry that produces this specimen's raw_dir, or None."""
    parts = Path(SPECIMENS[sp]["raw_dir"]).parts
    if len(parts) >= 4 and parts[0] == RES and parts[1] == "simulated" and parts[2] in config["simulate"]:
        return parts[2]
    return None


def _check_raw_dirs():
    for sp, row in SPECIMENS.items():
        if simulated_source(sp) is None:
            d = Path(row["raw_dir"])
            if not d.is_dir():
                _fail(
                    f"{config['specimens']}: specimen {sp!r}: raw_dir {str(d)!r} does not exist; "
                    "fix the raw_dir column (paths are relative to the workflow folder)"
                )


_check_raw_dirs()


@functools.cache
def raw_files(sp):
    d = Path(SPECIMENS[sp]["raw_dir"])
    return tuple(
        sorted(
            str(p)
            for p in d.iterdir()
            if p.is_file() and not gio.is_hidden_or_system(p) and p.suffix.lower() in gio.IMAGE_SUFFIXES
        )
    )


def raw_inputs(wildcards):
    """The register rule's input: the simulate output folder, or the photos themselves
    (so replacing one photo reruns that specimen)."""
    sim = simulated_source(wildcards.specimen)
    if sim is not None:
        return f"{RES}/simulated/{sim}"
    return list(raw_files(wildcards.specimen))


@functools.cache
def specimen_shape(sp):
    """(slices, height, width, channels, bytes per sample) from the sheet and the first
    photo's header: cheap, so a dry run on many specimens stays fast."""
    sim = simulated_source(sp)
    if sim is not None:
        s = config["simulate"][sim]
        n = s["n_slices"] if s.get("split", "pair") == "none" else (s["n_slices"] + 1) // 2
        return n, s["height"], s["width"], 3, 1
    files = raw_files(sp)
    if not files:
        return 1, 1000, 800, 3, 1  # the register job reports the empty folder
    try:
        info = gio.image_info(Path(files[0]))
        n = len(files) if len(files) > 1 else gio.count_pages(Path(files[0]))
    except gio.InputError as e:
        _fail(f"specimen {sp!r}: {e}")
    return n, info.height, info.width, info.channels, 1 if info.dtype == "uint8" else 2


def slice_mb(sp):
    n, h, w, c, b = specimen_shape(sp)
    return h * w * c * b / 1e6


def volume_mb(sp):
    n, h, w, c, b = specimen_shape(sp)
    v = PARAMS[sp]["volume"]
    return n * h * w * b / 1e6 / (v["xy_factor"] ** 2 * v["z_factor"])


def n_slices(sp):
    return specimen_shape(sp)[0]


def recons(sp):
    """Reconstructions of a specimen: the whole one and its named dissections."""
    return ["whole"] + list(config["dissections"].get(sp, {}))


def dissection(sp, recon):
    if recon == "whole":
        return None
    d = dict(config["dissections"][sp][recon])
    d["name"] = recon
    return d


def mask_dir(sp):
    return Path(config["retouch"]["dir"]) / sp


def _mask_files(d):
    d = Path(d)
    if not d.is_dir():
        return []
    return sorted(
        str(p) for p in d.iterdir() if p.is_file() and not gio.is_hidden_or_system(p) and p.suffix.lower() in MASK_SUFFIXES
    )


def mask_inputs(wildcards):
    """The retouch masks of a reconstruction: the specimen's, plus the dissection's own."""
    files = _mask_files(mask_dir(wildcards.specimen))
    d = dissection(wildcards.specimen, wildcards.recon)
    if d and d.get("mask_dir"):
        files += _mask_files(d["mask_dir"])
    return files


def _check_dissections():
    for sp in config["dissections"]:
        if sp not in SPECIMENS:
            _fail(f"config: dissections: specimen {sp!r} is not in {config['specimens']}")


_check_dissections()


def parse_part(name):
    """An assembly part is 'specimen' or 'specimen/dissection'."""
    sp, _, recon = name.partition("/")
    return sp, (recon or "whole")


def _check_assemblies():
    for asm, a in config["assemblies"].items():
        for p in a["parts"]:
            sp, recon = parse_part(p["part"])
            if sp not in SPECIMENS or recon not in recons(sp):
                _fail(
                    f"config: assemblies: {asm}: part {p['part']!r} is neither a specimen of "
                    f"{config['specimens']} nor a dissection of one; known: {', '.join(SPECIMENS)}"
                )


_check_assemblies()


wildcard_constraints:
    specimen="|".join(map(re.escape, SPECIMENS)) if SPECIMENS else "^$",
    recon="[A-Za-z0-9][A-Za-z0-9_-]*",
    sim="|".join(map(re.escape, config["simulate"])) or "^$",
    assembly="|".join(map(re.escape, config["assemblies"])) or "^$",


def corrections_input(wildcards):
    p = Path("config/registration") / f"{wildcards.specimen}.tsv"
    return [str(p)] if p.exists() else []


def assembly_part_inputs(wildcards):
    files = {}
    for i, p in enumerate(config["assemblies"][wildcards.assembly]["parts"]):
        sp, recon = parse_part(p["part"])
        files[f"mesh{i}"] = f"{RES}/{sp}/mesh/{recon}.ply"
        files[f"transforms{i}"] = f"{RES}/{sp}/registered/transforms.tsv"
        files[f"slices{i}"] = f"{RES}/{sp}/registered/slices"
    return files


def assembly_parts(assembly):
    parts = []
    for i, p in enumerate(config["assemblies"][assembly]["parts"]):
        sp, recon = parse_part(p["part"])
        parts.append(
            {
                "name": sp if recon == "whole" else f"{sp}-{recon}",
                "specimen": sp,
                "recon": recon,
                "placement": p.get("placement", "identity" if i == 0 else "auto"),
                "colour": p.get("colour"),
                "channel": PARAMS[sp]["volume"]["channel"],
                **PARAMS[sp]["units"],
            }
        )
    return parts


def render_params():
    # The preset supplies frames/resolution/samples unless the config sets them.
    return {k: v for k, v in config["render"].items() if k != "xray_mode"}


def all_targets():
    t = []
    for sp in SPECIMENS:
        t += [
            f"{RES}/{sp}/registered/transforms.tsv",
            f"{RES}/{sp}/video/slices.mp4",
            f"{RES}/{sp}/threshold/threshold.json",
        ]
        if PARAMS[sp]["video"]["raw"]:
            t.append(f"{RES}/{sp}/video/raw.mp4")
        for r in recons(sp):
            t += [
                f"{RES}/{sp}/mesh/{r}_stats.json",
                f"{RES}/{sp}/render/{r}_turntable.mp4",
                f"{RES}/{sp}/render/{r}_xray.mp4",
            ]
    for asm in config["assemblies"]:
        t += [f"{RES}/assemblies/{asm}/placement.json", f"{RES}/assemblies/{asm}/render/turntable.mp4"]
    return t
