"""The checks of a project before any job runs: input folders outside the outputs, raw folders
that hold a stack, names Snakemake can read, tomographic inputs, dissections, assemblies (each
part its own grinding run) and the X-ray colormap. The first problem raises
:class:`~grindstack.io.InputError` naming the file and the fix.

Layer: workflow (inside :mod:`grindstack.project`; :class:`grindstack.project.Project` takes it in).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from grindstack import config as gcfg
from grindstack import io as gio
from grindstack import layout
from grindstack.palette import xray_colormap_lut
from grindstack.project.inputs import (
    MARKUP_FIX,
    RESERVED_RECON_SUFFIXES,
    TIFF_SUFFIXES,
    fingerprint,
    has_markup,
    list_masks,
    parse_part,
    part_placement,
    strip_markup,
)
from grindstack.retouch import check_object_colours

__all__ = ["ProjectChecks"]


class ProjectChecks:
    """The checks of :class:`grindstack.project.Project` before any job."""


    def check(self) -> None:
        """Every check that needs more than the schemas, before any job runs; the first
        problem raises :class:`~grindstack.io.InputError` naming the file and the fix."""
        self.check_outside_outputs()
        self.check_raw_dirs()
        self.check_names()
        for sp in self.tomo:
            self.check_tomo(sp)
        self.check_dissections()
        self.check_objects()
        self.check_assemblies()
        self.check_xray_colormap()

    def input_folders(self) -> list[tuple[str, Path]]:
        """``(where, folder)`` of every user input folder: each raw_dir (the simulator's own
        outputs left out), the retouch folder and each specimen's masks, each dissection's mask_dir."""
        sheet = self.config["specimens"]
        out = [(f"{sheet}: specimen {sp!r}: raw_dir", Path(row["raw_dir"])) for sp, row in self.specimens.items()
               if self.simulated_source(sp) is None]
        out.append(("config: retouch.dir", Path(self.config["retouch"]["dir"])))
        out += [(f"config: retouch.dir: the masks of specimen {sp!r}", self.mask_dir(sp)) for sp in self.specimens]
        out += [(f"config: dissections: {sp}: {name}: mask_dir", Path(d["mask_dir"]))
                for sp, ds in self.config["dissections"].items() for name, d in ds.items() if d.get("mask_dir")]
        return out

    def check_outside_outputs(self) -> None:
        """No input folder is, or lies inside, the workflow's outputs (``results/``) or
        Snakemake's own folder (``.snakemake/``): Snakemake deletes an output folder before the
        job that makes it, so the inputs would be gone (and the job fail)."""
        roots = [(Path(layout.RES).resolve(), f"{layout.RES}/, the workflow's outputs"),
                 (Path(".snakemake").resolve(), ".snakemake/, Snakemake's own folder")]
        for where, folder in self.input_folders():
            full = folder.resolve()
            for root, what in roots:
                if full == root or root in full.parents:
                    raise gio.InputError(
                        f"{where} {str(folder)!r} lies inside {what} (Snakemake deletes and rewrites what is "
                        f"there); copy those files to a folder outside {root.name}/ and point the path there")

    def check_raw_dirs(self) -> None:
        """Each raw_dir exists and holds at least 2 slices (or is a multi-page TIFF)."""
        for sp, row in self.specimens.items():
            if self.simulated_source(sp) is not None or sp in self.tomo:
                continue  # tomographic inputs: read and checked by tomo_volume, and check_tomo
            d = Path(row["raw_dir"])
            where = f"{self.config['specimens']}: specimen {sp!r}: raw_dir {str(d)!r}"
            if d.is_file() and d.suffix.lower() not in TIFF_SUFFIXES:
                raise gio.InputError(
                    f"{where} is a single {d.suffix or 'extension-less'} file; give the folder of the photos "
                    "(one image per slice) or a multi-page TIFF in the raw_dir column")
            if not d.is_file() and not d.is_dir():
                raise gio.InputError(f"{where} does not exist; fix the raw_dir column "
                                     "(paths are relative to the workflow folder)")
            n = self.raw_slice_count(sp)
            if n < 2:
                what = ("holds no slice images (BMP, PNG, JPEG or TIFF)" if n == 0
                        else f"has 1 slice ({self.raw_files(sp)[0]})")
                raise gio.InputError(f"{where} {what}; a stack needs at least 2 slices: add the photos "
                                     "or fix the raw_dir column")

    def check_names(self) -> None:
        """No ``<`` or ``>`` in a raw_dir, photo or mask name: Snakemake reads ``<word>`` in a
        path as a path variable (it stops the plan with ``UndefinedPathvarException``) and a
        page that shows the name would read it as markup."""
        for sp, row in self.specimens.items():
            if self.simulated_source(sp) is not None:
                continue
            where = f"{self.config['specimens']}: specimen {sp!r}"
            if has_markup(row["raw_dir"]):
                raise gio.InputError(f"{where}: raw_dir {row['raw_dir']!r} {MARKUP_FIX}")
            photos = self.raw_files(sp) if Path(row["raw_dir"]).exists() else ()
            folders = {folder for recon in self.recons(sp) for folder, _ in self.mask_folders(sp, recon)}
            for folder in sorted(folders):
                if has_markup(str(folder)):
                    raise gio.InputError(f"{where}: mask folder {str(folder)!r} {MARKUP_FIX}")
            named = [("photo", p) for p in photos]
            named += [("retouch mask", p) for folder in sorted(folders) for p in list_masks(folder)]
            for what, path in named:
                if has_markup(os.path.basename(path)):
                    raise gio.InputError(f"{where}: {what} {path!r} {MARKUP_FIX} "
                                         f"(e.g. {strip_markup(Path(path).name)!r})")

    def check_tomo(self, sp: str) -> None:
        """A tomographic input is one aligned volume: no registration method, no masks."""
        where = f"{self.config['specimens']}: specimen {sp!r}"
        kind = self.tomo[sp]["kind"]
        method = self.params[sp]["register"]["method"]
        if method not in gcfg.TOMO_REGISTER_METHODS:
            raise gio.InputError(f"{where}: register_method {method!r} is not available for a {kind} input, which "
                                 "is one aligned volume; empty the register_method cell (or set it to none)")
        mask_dirs = [self.mask_dir(sp)] + [Path(d["mask_dir"]) for d in self.config["dissections"].get(sp, {}).values()
                                           if d.get("mask_dir")]
        for folder in mask_dirs:
            if list_masks(folder):
                raise gio.InputError(f"{where}: {folder} holds retouch masks, which are not supported for a {kind} "
                                     "input yet; move them away (dissections with slices and roi work)")

    def check_dissections(self) -> None:
        """Every dissection belongs to a specimen of the sheet, its mask_dir exists, and it has one
        where it interpolates."""
        for sp, dissections in self.config["dissections"].items():
            if sp not in self.specimens:
                raise gio.InputError(f"config: dissections: specimen {sp!r} is not in {self.config['specimens']}")
            for name, d in dissections.items():
                if d.get("mask_dir") and not Path(d["mask_dir"]).is_dir():
                    what = "is a file, not a folder" if Path(d["mask_dir"]).exists() else "does not exist"
                    raise gio.InputError(
                        f"config: dissections: {sp}: {name}: mask_dir {d['mask_dir']!r} {what} (the dissection would "
                        "equal the whole specimen); create the folder with its masks, fix the path (relative to the "
                        "workflow folder) or remove the mask_dir key")
                if d.get("interpolate") and not d.get("mask_dir"):
                    raise gio.InputError(
                        f"config: dissections: {sp}: {name}: interpolate: true but no mask_dir (what it interpolates "
                        "are the dissection's own masks; the specimen's follow retouch.interpolate); add the "
                        "mask_dir of its key masks or remove the interpolate key")
                if name.lower() in ("whole", "objects") or name.lower().endswith(RESERVED_RECON_SUFFIXES):
                    raise gio.InputError(
                        f"config: dissections: {sp}: {name!r} would share file names with the outputs of another "
                        f"reconstruction (whole, objects.glb, <name>_removed.ply, <name>_xray.mp4, ...); rename it")

    def check_objects(self) -> None:
        """The objects of ``segment.objects`` (of the trained specimens): stroke colours the
        retouch convention can tell apart (:func:`grindstack.retouch.check_object_colours`),
        names that share no file names with a dissection's or another reconstruction's outputs;
        objects with no trained specimen to make them are an error (they would be ignored)."""
        if self.config["segment"]["objects"] and not any(self.objects(sp) for sp in self.specimens):
            raise gio.InputError(
                f"config: segment.objects {', '.join(self.config['segment']['objects'])}: no specimen of "
                f"{self.config['specimens']} has segment.method trained, which makes objects from strokes; set "
                "segment.method: trained (or trained in the sheet's segment column) or remove segment.objects")
        for sp in self.specimens:
            objects = self.objects(sp)
            check_object_colours(objects, "config")
            dissections = {d.lower(): d for d in self.config["dissections"].get(sp, {})}
            for name in objects:
                if name.lower() in dissections:
                    raise gio.InputError(
                        f"config: segment.objects {name!r} and dissections: {sp}: {dissections[name.lower()]!r} "
                        "would share their outputs (mesh, volume, turntable, the object in objects.glb); rename one")
                if name.lower().endswith(RESERVED_RECON_SUFFIXES):
                    raise gio.InputError(
                        f"config: segment.objects {name!r} would share file names with the outputs of another "
                        f"reconstruction (<name>_removed.ply, <name>_xray.mp4, ...); rename it")

    def check_xray_colormap(self) -> None:
        """``render.xray_colormap`` is grey or a colormap matplotlib knows."""
        if str(self.config["render"]["xray_colormap"]).lower() not in ("grey", "gray"):
            try:
                xray_colormap_lut(self.config["render"]["xray_colormap"])
            except gio.InputError as e:
                raise gio.InputError(f"config: {e}") from None

    def check_assemblies(self) -> None:
        """Each assembly names known parts, each once, and joins different grinding runs."""
        for asm, a in self.config["assemblies"].items():
            where = f"config: assemblies: {asm}"
            names = [p["part"] for p in a["parts"]]
            for i, p, sp, recon in self.assembly_part_specs(asm):
                if sp in self.tomo:
                    raise gio.InputError(
                        f"{where}: part {p['part']!r} is a tomographic input ({self.tomo[sp]['kind']}); assemblies "
                        "join ground part and counterpart photographs: remove it from the assembly")
                if sp not in self.specimens or recon not in self.recons(sp):
                    raise gio.InputError(
                        f"{where}: part {p['part']!r} is neither a specimen of {self.config['specimens']} "
                        f"nor a dissection of one; known: {', '.join(self.specimens)}")
                # an assembly joins different grinding runs: a part matched to itself gives a
                # confident, meaningless placement
                if p["part"] in names[:i]:
                    raise gio.InputError(
                        f"{where}: part {p['part']!r} is listed twice; an assembly joins different "
                        "specimens (part and counterpart): name the counterpart's own specimen")
            self._check_distinct_runs(asm, a)

    def _check_distinct_runs(self, asm: str, a: dict) -> None:
        where = f"config: assemblies: {asm}"
        names = [p["part"] for p in a["parts"]]
        sps = [parse_part(n)[0] for n in names]
        for i, p in enumerate(a["parts"][1:], start=1):
            if part_placement(i, p) == "auto" and sps[i] == sps[0]:
                raise gio.InputError(
                    f"{where}: part {names[i]!r} would be placed automatically against {names[0]!r}, a "
                    f"reconstruction of the same specimen {sps[0]!r}: its faces are the same photos; name the "
                    "counterpart's own specimen (or give a manual placement)")
        distinct = list(dict.fromkeys(sps))
        for i, x in enumerate(distinct):
            for y in distinct[i + 1:]:
                why = self.same_photos(x, y)
                if why:
                    raise gio.InputError(
                        f"{where}: specimens {x!r} and {y!r} are the same grinding run: {why}; fix the raw_dir "
                        f"column of {self.config['specimens']} so each part has its own photos")

    def raw_identity(self, sp: str) -> tuple:
        """A cheap identity of a specimen's raw photos: for a simulated run the simulate entry
        (its config) and the half; otherwise the sorted file sizes and the fingerprints of the
        first and last photo."""
        sim = self.simulated_source(sp)
        if sim is not None:
            half = Path(self.specimens[sp]["raw_dir"]).parts[3:]
            return ("simulated", json.dumps(self.config["simulate"][sim], sort_keys=True), half)
        listing = self.raw_listing(sp)
        if not listing:
            return ("empty", str(Path(self.specimens[sp]["raw_dir"]).resolve()))
        return ("photos", tuple(sorted(size for _, size, _ in listing)), fingerprint(listing[0][0]),
                fingerprint(listing[-1][0]))

    def recorded_photo_checksums(self, sp: str) -> set[str] | None:
        """{sha256} of the raw photos in the specimen's registration provenance, when that
        record matches the photos now (same paths and sizes); else None."""
        prov = Path(layout.registration_provenance(sp))
        if self.simulated_source(sp) is not None or not prov.is_file():
            return None
        try:
            rec = json.loads(prov.read_text(encoding="utf-8"))
            inputs = [i for i in rec["inputs"] if not Path(i["path"]).parts[:2] == ("config", "registration")]
            recorded = sorted((i["path"], int(i["bytes"])) for i in inputs)
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if recorded != sorted((p, size) for p, size, _ in self.raw_listing(sp)):
            return None
        return {i["sha256"] for i in inputs}

    def same_photos(self, a: str, b: str) -> str | None:
        """Why the raw photos of specimens ``a`` and ``b`` are the same, or None."""
        da, db = Path(self.specimens[a]["raw_dir"]), Path(self.specimens[b]["raw_dir"])
        if da.resolve() == db.resolve():
            return f"both have raw_dir {str(da)!r}"
        if self.raw_identity(a) == self.raw_identity(b):
            return (f"their raw photos are copies of each other ({str(da)!r} and {str(db)!r}: same sizes, "
                    "same first and last photo)")
        ra, rb = self.recorded_photo_checksums(a), self.recorded_photo_checksums(b)
        if ra and rb and len(ra & rb) * 2 > min(len(ra), len(rb)):
            pa, pb = (layout.registration_provenance(x) for x in (a, b))
            return (f"{len(ra & rb)} of their photos have the same SHA-256 in {pa} and {pb} (if you have "
                    "replaced the photos since, delete those two provenance files)")
        return None
