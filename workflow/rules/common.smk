# Shared set-up: config and sheet validation, wildcard constraints, input functions and
# resource estimates computed from each specimen's real size.
import functools
import hashlib
import json
import os
import re
import stat
import sys
from pathlib import Path

sys.path.insert(0, str(Path(workflow.basedir) / "src"))

from grindstack import config as gcfg  # noqa: E402
from grindstack import io as gio  # noqa: E402
from grindstack.provenance import code_digest  # noqa: E402
from grindstack.palette import object_colours as _object_colours  # noqa: E402
from grindstack.render import PRESETS  # noqa: E402
from grindstack.retouch import MASK_SUFFIXES  # noqa: E402
from grindstack.viewer import assets_digest as _viewer_assets_digest  # noqa: E402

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


TIFF_SUFFIXES = (".tif", ".tiff")


@functools.cache
def raw_listing(sp):
    """((path, bytes, mtime_ns), ...) of a specimen's raw photos in name order: the image
    files of its raw_dir, or the raw_dir itself when it is a multi-page TIFF. One stat
    per file, so the dry run stays fast."""
    d = Path(SPECIMENS[sp]["raw_dir"])
    if d.is_file():
        st = d.stat()
        return ((str(d), st.st_size, st.st_mtime_ns),)
    out = []
    with os.scandir(d) as entries:  # plain strings: 15,000 photos cost a few ms
        for e in entries:
            name = e.name
            if name.startswith(".") or name.lower() in gio.SYSTEM_FILES:
                continue
            if os.path.splitext(name)[1].lower() not in gio.IMAGE_SUFFIXES:
                continue
            try:
                st = e.stat()
            except OSError:
                continue
            if stat.S_ISREG(st.st_mode):
                out.append((os.path.join(str(d), name), st.st_size, st.st_mtime_ns))
    return tuple(sorted(out))


def raw_files(sp):
    return tuple(p for p, _, _ in raw_listing(sp))


@functools.cache
def raw_digest(sp):
    """Identity of a specimen's raw photos (every file's name, size and mtime_ns), a
    `params:` value of the rules that read them: any change of the set reruns that
    specimen, including a photo replaced by a copy with an older time (`cp -p`,
    `rsync -a`), which the modification-time check alone misses."""
    sim = simulated_source(sp)
    if sim is not None:
        return f"simulated {sim}"  # the simulate rule's output; its params cover it
    listing = raw_listing(sp)
    text = "".join(f"{os.path.basename(path)}\t{size}\t{mtime_ns}\n" for path, size, mtime_ns in listing)
    return f"{len(listing)} files {hashlib.sha256(text.encode()).hexdigest()[:20]}"


@functools.cache
def raw_slice_count(sp):
    """Slices of a (non-simulated) specimen: its image files, or the pages of its one TIFF."""
    files = raw_files(sp)
    if len(files) == 1 and Path(files[0]).suffix.lower() in TIFF_SUFFIXES:
        try:
            return gio.count_pages(Path(files[0]))
        except gio.InputError as e:
            _fail(f"specimen {sp!r}: {e}")
    return len(files)


def _check_raw_dirs():
    for sp, row in SPECIMENS.items():
        if simulated_source(sp) is not None:
            continue
        d = Path(row["raw_dir"])
        where = f"{config['specimens']}: specimen {sp!r}: raw_dir {str(d)!r}"
        if d.is_file():
            if d.suffix.lower() not in TIFF_SUFFIXES:
                _fail(
                    f"{where} is a single {d.suffix or 'extension-less'} file; give the folder of the photos "
                    "(one image per slice) or a multi-page TIFF in the raw_dir column"
                )
        elif not d.is_dir():
            _fail(f"{where} does not exist; fix the raw_dir column (paths are relative to the workflow folder)")
        files = raw_files(sp)
        n = raw_slice_count(sp)
        if n < 2:
            what = "holds no slice images (BMP, PNG, JPEG or TIFF)" if n == 0 else f"has 1 slice ({files[0]})"
            _fail(f"{where} {what}; a stack needs at least 2 slices: add the photos or fix the raw_dir column")


_check_raw_dirs()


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
        n = raw_slice_count(sp)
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


def _fingerprint(path, chunk=1 << 20):
    """SHA-256 of a file's size, first and last MiB: cheap, and never equal for two
    different photos of a grinding run (their pixels differ everywhere)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        size = fh.seek(0, 2)
        h.update(str(size).encode())
        fh.seek(0)
        h.update(fh.read(chunk))
        fh.seek(max(chunk, size - chunk))
        h.update(fh.read(chunk))
    return h.hexdigest()


def raw_identity(sp):
    """A cheap identity of a specimen's raw photos: for a simulated run the simulate entry
    (its config) and the half; otherwise the sorted file sizes and the fingerprints of the
    first and last photo."""
    sim = simulated_source(sp)
    if sim is not None:
        half = Path(SPECIMENS[sp]["raw_dir"]).parts[3:]
        return ("simulated", json.dumps(config["simulate"][sim], sort_keys=True), half)
    listing = raw_listing(sp)
    if not listing:
        return ("empty", str(Path(SPECIMENS[sp]["raw_dir"]).resolve()))
    return ("photos", tuple(sorted(size for _, size, _ in listing)), _fingerprint(listing[0][0]),
            _fingerprint(listing[-1][0]))


def _recorded_photo_checksums(sp):
    """{sha256} of the raw photos in the specimen's registration provenance, when that
    record matches the photos now (same paths and sizes); else None."""
    prov = Path(RES) / sp / "registered" / "transforms.provenance.json"
    if simulated_source(sp) is not None or not prov.is_file():
        return None
    try:
        rec = json.loads(prov.read_text(encoding="utf-8"))
        inputs = [i for i in rec["inputs"] if not Path(i["path"]).parts[:2] == ("config", "registration")]
        recorded = sorted((i["path"], int(i["bytes"])) for i in inputs)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if recorded != sorted((p, size) for p, size, _ in raw_listing(sp)):
        return None
    return {i["sha256"] for i in inputs}


def _same_photos(a, b):
    """Why the raw photos of specimens a and b are the same, or None."""
    da, db = Path(SPECIMENS[a]["raw_dir"]), Path(SPECIMENS[b]["raw_dir"])
    if da.resolve() == db.resolve():
        return f"both have raw_dir {str(da)!r}"
    if raw_identity(a) == raw_identity(b):
        return (f"their raw photos are copies of each other ({str(da)!r} and {str(db)!r}: same sizes, "
                "same first and last photo)")
    ra, rb = _recorded_photo_checksums(a), _recorded_photo_checksums(b)
    if ra and rb and len(ra & rb) * 2 > min(len(ra), len(rb)):
        pa, pb = (f"{RES}/{x}/registered/transforms.provenance.json" for x in (a, b))
        return (f"{len(ra & rb)} of their photos have the same SHA-256 in {pa} and {pb} (if you have "
                "replaced the photos since, delete those two provenance files)")
    return None


def _check_assemblies():
    for asm, a in config["assemblies"].items():
        for p in a["parts"]:
            sp, recon = parse_part(p["part"])
            if sp not in SPECIMENS or recon not in recons(sp):
                _fail(
                    f"config: assemblies: {asm}: part {p['part']!r} is neither a specimen of "
                    f"{config['specimens']} nor a dissection of one; known: {', '.join(SPECIMENS)}"
                )
        # An assembly joins different grinding runs (part and counterpart): a part matched
        # to itself gives a confident, meaningless placement.
        names = [p["part"] for p in a["parts"]]
        for i, name in enumerate(names):
            if name in names[:i]:
                _fail(f"config: assemblies: {asm}: part {name!r} is listed twice; an assembly joins different "
                      "specimens (part and counterpart): name the counterpart's own specimen")
        sps = [parse_part(n)[0] for n in names]
        ref = sps[0]
        for i, p in enumerate(a["parts"][1:], start=1):
            if p.get("placement", "auto") == "auto" and sps[i] == ref:
                _fail(f"config: assemblies: {asm}: part {names[i]!r} would be placed automatically against "
                      f"{names[0]!r}, a reconstruction of the same specimen {ref!r}: its faces are the same "
                      "photos; name the counterpart's own specimen (or give a manual placement)")
        distinct = list(dict.fromkeys(sps))
        for i, x in enumerate(distinct):
            for y in distinct[i + 1 :]:
                why = _same_photos(x, y)
                if why:
                    _fail(f"config: assemblies: {asm}: specimens {x!r} and {y!r} are the same grinding run: "
                          f"{why}; fix the raw_dir column of {config['specimens']} so each part has its own photos")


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
    # The preset supplies frames/resolution/samples unless the config sets them. The
    # xray_* keys are the X-ray's (render.smk), not the turntable's.
    return {k: v for k, v in config["render"].items() if not k.startswith("xray_")}


def xray_resolution():
    """The X-ray frames are the turntable's: render.resolution, else the preset's."""
    return list(config["render"].get("resolution") or PRESETS[config["render"]["preset"]]["resolution"])


def xray_params():
    r = config["render"]
    return {
        "frames": r.get("frames", 36),
        "fps": r.get("fps", 12),
        "mode": r["xray_mode"],
        "gamma": r["xray_gamma"],
        "colormap": r["xray_colormap"],
        "axis": r["axis"],
        "elevation_deg": r["elevation_deg"],
        "direction": r["direction"],
        "resolution": xray_resolution(),
    }


def xray_inputs(wildcards):
    """The volume; in fossil mode also the threshold and the mesh (its pieces and framing)."""
    sp, recon = wildcards.specimen, wildcards.recon
    files = {"tif": f"{RES}/{sp}/volume/{recon}.tif"}
    if config["render"]["xray_mode"] == "fossil":
        files["threshold"] = f"{RES}/{sp}/threshold/threshold.json"
        files["mesh"] = f"{RES}/{sp}/mesh/{recon}.ply"
    return files


def keep_radius_vox(sp):
    # the mesh's vertices lie within about `downsample` voxels of the voxels they came from
    return max(1, int(PARAMS[sp]["mesh"]["downsample"]))


def _check_xray_colormap():
    if str(config["render"]["xray_colormap"]).lower() not in ("grey", "gray"):
        from grindstack.render import xray_colormap_lut

        try:
            xray_colormap_lut(config["render"]["xray_colormap"])
        except gio.InputError as e:
            _fail(f"config: {e}")


_check_xray_colormap()


def assembly_xray_inputs(wildcards):
    files = {
        "placement": f"{RES}/assemblies/{wildcards.assembly}/placement.json",
        "parts": f"{RES}/assemblies/{wildcards.assembly}/parts",
    }
    for i, p in enumerate(config["assemblies"][wildcards.assembly]["parts"]):
        sp, recon = parse_part(p["part"])
        files[f"volume{i}"] = f"{RES}/{sp}/volume/{recon}.tif"
        files[f"threshold{i}"] = f"{RES}/{sp}/threshold/threshold.json"  # read in fossil mode only
    return files


def assembly_volume_mb(assembly):
    return sum(volume_mb(parse_part(p["part"])[0]) for p in config["assemblies"][assembly]["parts"])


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
                f"{RES}/{sp}/render/{r}_side_by_side.mp4",
            ]
        t.append(f"{RES}/{sp}/qc.json")
    t.append(f"{RES}/qc.html")
    for asm in config["assemblies"]:
        t += [f"{RES}/assemblies/{asm}/placement.json", f"{RES}/assemblies/{asm}/render/turntable.mp4"]
        t += [f"{RES}/assemblies/{asm}/render/xray.mp4", f"{RES}/assemblies/{asm}/render/side_by_side.mp4"]
        t.append(f"{RES}/assemblies/{asm}/viewer.html")
    t += [f"{RES}/{sp}/viewer.html" for sp in SPECIMENS]
    return t


def print_qc_summary():
    """End of a run: each specimen's QC warnings and errors, in a few lines."""
    from grindstack.qc import run_summary

    lines = run_summary(Path(RES), SPECIMENS)
    if lines:
        sys.stderr.write("grindstack QC (details and figures: results/qc.html):\n" + "\n".join(lines) + "\n")
    else:
        sys.stderr.write("grindstack QC: no warnings or errors\n")


def assembly_join_inputs(wildcards):
    """The volumes and thresholds of the parts joined at the split (the first part and the
    automatically placed ones): the merged model is meshed from them as one surface."""
    files = {}
    for i, p in enumerate(config["assemblies"][wildcards.assembly]["parts"]):
        if i == 0 or p.get("placement", "auto") == "auto":
            sp, recon = parse_part(p["part"])
            files[f"volume{i}"] = f"{RES}/{sp}/volume/{recon}.tif"
            files[f"volume_json{i}"] = f"{RES}/{sp}/volume/{recon}.json"
            files[f"threshold{i}"] = f"{RES}/{sp}/threshold/threshold.json"
    return files


# ----------------------------------------------------------------------------- viewer (viewer.smk)


def specimen_colours(sp):
    """{recon: linear RGB} of a specimen's objects: the whole in render.base_colour, each
    dissection in its configured colour or the next colour of the palette."""
    given = {name: d.get("colour") for name, d in config["dissections"].get(sp, {}).items()}
    return {k: list(v) for k, v in _object_colours(recons(sp), given, config["render"].get("base_colour")).items()}


def turntable_colours(wc):
    """The turntable's colour of a dissection (None for the whole: render.base_colour)."""
    if wc.recon == "whole":
        return None
    return [specimen_colours(wc.specimen)[wc.recon]]


def viewer_targets():
    pages = [f"{RES}/{sp}/viewer.html" for sp in SPECIMENS]
    return pages + [f"{RES}/assemblies/{a}/viewer.html" for a in config["assemblies"]]


def assembly_viewer_inputs(wildcards):
    files = {"glb": f"{RES}/assemblies/{wildcards.assembly}/merged.glb",
             "placement": f"{RES}/assemblies/{wildcards.assembly}/placement.json"}
    for i, p in enumerate(config["assemblies"][wildcards.assembly]["parts"]):
        sp, _ = parse_part(p["part"])
        files[f"slices{i}"] = f"{RES}/{sp}/registered/slices"
        files[f"transforms{i}"] = f"{RES}/{sp}/registered/transforms.tsv"
    return files


def assembly_viewer_runs(assembly):
    runs = []
    for p in config["assemblies"][assembly]["parts"]:
        sp, _ = parse_part(p["part"])
        runs.append({"specimen": sp, "slices_dir": f"{RES}/{sp}/registered/slices",
                     "transforms_tsv": f"{RES}/{sp}/registered/transforms.tsv", **PARAMS[sp]["units"]})
    return runs
