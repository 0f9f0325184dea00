"""The project a run works on: the validated config and specimen sheet, and what the workflow
derives from them — each specimen's raw inputs and their identity, its size and the resources
its jobs need, its reconstructions and masks, the assemblies' part lists, the render settings
and the targets of ``rule all``.

The Snakefile's ``common.smk`` builds one :class:`Project` and keeps only the wiring (input
functions and wildcard constraints); everything here is plain Python, tested without
Snakemake (``tests/test_project.py``). Paths are relative to the workflow folder, outputs under
``results/``.

Layer: the top of the package (beside the rule scripts): it may import any stage module.
"""

from __future__ import annotations

import bisect
import functools
import hashlib
import json
import os
import stat
from pathlib import Path

from grindstack import config as gcfg
from grindstack import io as gio
from grindstack import layout
from grindstack.palette import object_colours, xray_colormap_lut
from grindstack.params import read_corrections, resolve_preset
from grindstack.tomo import probe_tomo, source_files

TIFF_SUFFIXES = (".tif", ".tiff")
#: a dissection named like this would share file names with another reconstruction's outputs
RESERVED_RECON_SUFFIXES = ("_removed", "_xray", "_turntable", "_side_by_side", "_stats", "_timing", "_poster")


def parse_part(name: str) -> tuple[str, str]:
    """An assembly part is ``specimen`` or ``specimen/dissection``: ``(specimen, recon)``."""
    sp, _, recon = name.partition("/")
    return sp, (recon or "whole")


def part_placement(index: int, part: dict):
    """An assembly part's placement: as configured, else ``identity`` for the first part (the
    reference frame) and ``auto`` for the others."""
    return part.get("placement", "identity" if index == 0 else "auto")


def fingerprint(path, chunk: int = 1 << 20) -> str:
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


def list_raw_folder(folder: Path, *, any_suffix: bool = False) -> tuple[tuple[str, int, int], ...]:
    """``((path, bytes, mtime_ns), ...)`` of the image files of a raw folder (every file with
    ``any_suffix``: a DICOM series) in name order (hidden and system files skipped; one
    ``stat`` per file, so 15,000 photos cost a few ms)."""
    out = []
    with os.scandir(folder) as entries:
        for e in entries:
            name = e.name
            if name.startswith(".") or name.lower() in gio.SYSTEM_FILES:
                continue
            if not any_suffix and os.path.splitext(name)[1].lower() not in gio.IMAGE_SUFFIXES:
                continue
            try:
                st = e.stat()
            except OSError:
                continue
            if stat.S_ISREG(st.st_mode):
                out.append((os.path.join(str(folder), name), st.st_size, st.st_mtime_ns))
    return tuple(sorted(out))


MARKUP_FIX = ("has '<' or '>' in its name, which Snakemake reads as a path variable and a web page as "
              "markup; rename it without '<' and '>'")


def has_markup(name: str) -> bool:
    """Whether a file or folder name holds ``<`` or ``>`` (:meth:`Project.check_names`)."""
    return "<" in name or ">" in name


def strip_markup(name: str) -> str:
    """A name without its ``<`` and ``>`` (the rename a check error suggests)."""
    return name.replace("<", "").replace(">", "")


def list_masks(folder) -> list[str]:
    """The retouch mask files of a folder (none if it does not exist), in name order."""
    d = Path(folder)
    if not d.is_dir():
        return []
    return sorted(str(p) for p in d.iterdir()
                  if p.is_file() and not gio.is_hidden_or_system(p) and p.suffix.lower() in gio.MASK_SUFFIXES)


class Project:
    """The config and sheet of one run and everything derived from them.

    Parameters
    ----------
    config : dict
        The validated config (schema defaults filled in), as Snakemake holds it.
    specimens : dict
        ``{specimen: sheet row}`` from :func:`grindstack.config.load_sheet`.
    """

    def __init__(self, config: dict, specimens: dict):
        self.config = config
        self.specimens = specimens
        gio.set_max_image_mpx((config.get("discovery") or {}).get("max_image_mpx"))  # the headers read here
        self.params = {sp: gcfg.specimen_params(config, row) for sp, row in specimens.items()}
        #: tomographic inputs (DICOM series, NIfTI, NRRD, signed/float TIFF): read once into the
        #: volume by the tomo_volume rule; the photo rules never see them
        self.tomo = {sp: self.params[sp]["tomo"] for sp in specimens if self.params[sp]["tomo"]}
        self.raw_listing = functools.cache(self._raw_listing)
        self.specimen_shape = functools.cache(self._specimen_shape)
        self.raw_slice_count = functools.cache(self._raw_slice_count)
        self.slice_names = functools.cache(self._slice_names)
        self.dropped_slices = functools.cache(self._dropped_slices)

    @classmethod
    def load(cls, config: dict, schemas: Path) -> Project:
        """Validate ``config`` (updated in place with the defaults) and its sheet, check the
        project (:meth:`check`) and return it; bad input raises :class:`~grindstack.io.InputError`."""
        config.update(gcfg.validate_config(config, Path(schemas) / "config.schema.yaml"))
        specimens = gcfg.load_sheet(config["specimens"], Path(schemas) / "specimens.schema.yaml")
        project = cls(config, specimens)
        project.check()
        return project

    # ------------------------------------------------------------------ raw inputs

    def simulated_source(self, sp: str) -> str | None:
        """Name of the ``simulate`` entry that produces this specimen's raw_dir, or None."""
        parts = Path(self.specimens[sp]["raw_dir"]).parts
        if len(parts) >= 4 and Path(*parts[:3]) == Path(layout.simulated(parts[2])) and parts[2] in self.config["simulate"]:
            return parts[2]
        return None

    def _raw_listing(self, sp: str) -> tuple[tuple[str, int, int], ...]:
        """``((path, bytes, mtime_ns), ...)`` of a specimen's raw photos in name order: the
        image files of its raw_dir, or the raw_dir itself when it is a multi-page TIFF."""
        d = Path(self.specimens[sp]["raw_dir"])
        if d.is_file():  # a multi-page TIFF, or a NIfTI/NRRD volume (with an .nhdr's data file)
            files = source_files(d) if sp in self.tomo else [d]
            return tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files if f.is_file())
        return list_raw_folder(d, any_suffix=sp in self.tomo)

    def raw_files(self, sp: str) -> tuple[str, ...]:
        """The raw photo files of a specimen (or its one multi-page TIFF)."""
        return tuple(p for p, _, _ in self.raw_listing(sp))

    def raw_inputs(self, sp: str):
        """The register rule's input: the simulate output folder, or the photos themselves
        (so replacing one photo reruns that specimen)."""
        sim = self.simulated_source(sp)
        if sim is not None:
            return layout.simulated(sim)
        return list(self.raw_files(sp))

    def raw_digest(self, sp: str) -> str:
        """Identity of a specimen's raw photos (every file's name, size and mtime_ns), a
        ``params:`` value of the rules that read them: any change of the set reruns that
        specimen, including a photo replaced by a copy with an older time (``cp -p``,
        ``rsync -a``), which the modification-time check alone misses."""
        sim = self.simulated_source(sp)
        if sim is not None:
            return f"simulated {sim}"  # the simulate rule's output; its params cover it
        listing = self.raw_listing(sp)
        text = "".join(f"{os.path.basename(path)}\t{size}\t{mtime_ns}\n" for path, size, mtime_ns in listing)
        return f"{len(listing)} files {hashlib.sha256(text.encode()).hexdigest()[:20]}"

    def _raw_slice_count(self, sp: str) -> int:
        """Slices of a (non-simulated) specimen: its image files, or the pages of its one TIFF."""
        files = self.raw_files(sp)
        if len(files) == 1 and Path(files[0]).suffix.lower() in TIFF_SUFFIXES:
            try:
                return gio.count_pages(Path(files[0]))
            except gio.InputError as e:
                raise gio.InputError(f"specimen {sp!r}: {e}") from None
        return len(files)

    def corrections_input(self, sp: str) -> list[str]:
        """The specimen's manual registration corrections file, if the user wrote one."""
        p = Path("config/registration") / f"{sp}.tsv"
        return [str(p)] if p.exists() else []

    def _dropped_slices(self, sp: str) -> frozenset[str] | None:
        """The slice names the corrections file drops (empty without one), or None where the
        file or the slice names cannot be read (registration refuses the file, naming it)."""
        files = self.corrections_input(sp)
        if not files:
            return frozenset()
        names = self.slice_names(sp)
        if names is None:
            return None
        try:
            corrections = read_corrections(Path(files[0]), list(names))
        except (gio.InputError, OSError, ValueError):
            return None
        return frozenset(n for n, c in corrections.items() if c.drop)

    # ------------------------------------------------------------------ size and resources

    def _specimen_shape(self, sp: str) -> tuple[int, int, int, int, int]:
        """(slices, height, width, channels, bytes per sample) from the sheet and the first
        photo's header: cheap, so a dry run on many specimens stays fast."""
        sim = self.simulated_source(sp)
        if sim is not None:
            s = self.config["simulate"][sim]
            n = s["n_slices"] if s.get("split", "pair") == "none" else (s["n_slices"] + 1) // 2
            return n, s["height"], s["width"], 3, 1
        if sp in self.tomo:
            try:  # the header's claims are checked here too (a 60000x60000 DICOM, a corrupt TIFF)
                n, h, w, b = probe_tomo(Path(self.specimens[sp]["raw_dir"]))
            except gio.InputError as e:
                raise gio.InputError(f"specimen {sp!r}: {e}") from None
            return n, h, w, 1, b
        files = self.raw_files(sp)
        if not files:
            return 1, 1000, 800, 3, 1  # the register job reports the empty folder
        try:
            info = gio.image_info(Path(files[0]))
        except gio.InputError as e:
            raise gio.InputError(f"specimen {sp!r}: {e}") from None
        return self.raw_slice_count(sp), info.height, info.width, info.channels, 1 if info.dtype == "uint8" else 2

    def n_slices(self, sp: str) -> int:
        """Number of slices of a specimen."""
        return self.specimen_shape(sp)[0]

    def slice_mb(self, sp: str) -> float:
        """Size of one raw photo in memory, MB."""
        _, h, w, c, b = self.specimen_shape(sp)
        return h * w * c * b / 1e6

    def slice_mpx(self, sp: str) -> float:
        """Pixels of one raw photo, millions."""
        _, h, w, _, _ = self.specimen_shape(sp)
        return h * w / 1e6

    def volume_mb(self, sp: str) -> float:
        """Size of the specimen's grey volume after the average-down, MB."""
        n, h, w, _, b = self.specimen_shape(sp)
        v = self.params[sp]["volume"]
        return n * h * w * b / 1e6 / (v["xy_factor"] ** 2 * v["z_factor"])

    def tomo_mb(self, sp: str) -> float:
        """The volume of a tomographic input in MB (from its header), before average-down."""
        n, h, w, _, b = self.specimen_shape(sp)
        return n * h * w * b / 1e6

    def assembly_volume_mb(self, asm: str) -> float:
        """Sum of the volumes of an assembly's parts, MB."""
        return sum(self.volume_mb(parse_part(p["part"])[0]) for p in self.config["assemblies"][asm]["parts"])

    def slab_slices(self, sp: str, slab: str | None) -> int:
        """Slices a job of ``sp`` works on: its slab's (the last one may be shorter), or the
        whole stack's for a specimen-wide job (``slab`` None)."""
        return self.n_slices(sp) if slab is None else len(self.slab_positions(sp, slab))

    def slab_volume_mb(self, sp: str, slab: str | None = None) -> float:
        """The grey volume of one slab (or of the whole specimen) after the average-down, MB."""
        return self.volume_mb(sp) * self.slab_slices(sp, slab) / max(1, self.n_slices(sp))

    def mem_mb(self, rule: str, name: str, slab: str | None = None) -> int:
        """Memory (MB) the job of ``rule`` for specimen or assembly ``name`` (and ``slab``, for
        the slab jobs) needs: a model of what the stage holds at once (photos in flight, a
        slab of the volume and its float copies, the mesh), so a cluster run asks for what the
        data need. The slab jobs and the jobs that stream the volume slab by slab are bounded
        by the slab, not by the specimen."""
        if rule == "simulate":
            s = self.config["simulate"][name]
            return 600 + int(s["n_slices"] * s["height"] * s["width"] * 2 / 1e6)
        if rule == "assemble":  # the joined field: float32 of both halves (x 4 per uint8 voxel), meshed
            return int(3000 + 12 * self.assembly_volume_mb(name))
        if rule == "assembly_xray":
            return int(600 + 8 * self.assembly_volume_mb(name))
        if rule in ("tomo_volume", "tomo_video"):  # the whole volume in its type, and float copies
            return int(500 + 12 * self.tomo_mb(name) if rule == "tomo_volume" else 400 + 2 * self.tomo_mb(name))
        return int(self._photo_mem_models(name, slab)[rule])

    def _photo_mem_models(self, sp: str, slab: str | None) -> dict[str, float]:
        """:meth:`mem_mb` of the photo specimens' rules (MB), from one photo's size, the
        slab's volume and the specimen's volume."""
        slice_mb, volume_mb = self.slice_mb(sp), self.volume_mb(sp)
        slab_mb = self.slab_volume_mb(sp, slab)
        f = int(self.params[sp]["mesh"]["downsample"])
        largest_slab_mb = max(self.slab_volume_mb(sp, s) for s in self.slabs(sp))
        # segment.method trained: the features (87 float32 a pixel, ~116 MB a MB of RGB photo) of the
        # slices a prediction needs (itself and 4 neighbours) plus a batch of 200,000 pixels'
        trained = 600 * slice_mb + 200 if self.params[sp]["segment"]["method"] == "trained" else 0
        return {
            # photos in flight (one per thread, with their grey float copies) and the datum
            "register_datum": 500 + 40 * slice_mb,
            "register_fit": 500 + 40 * slice_mb,
            # every slice's coarse footprint (0.45 MB for a 3000x2400 photo: measured 720 MiB at 600 slices)
            "register_plan": 500 + 4 * slice_mb + self.n_slices(sp) * slice_mb / 40,
            "register_warp": 500 + 20 * slice_mb,
            "register": 500 + 4 * slice_mb,
            "video": 400 + 10 * slice_mb,
            "templates": 400 + 10 * slice_mb,
            # suggest: the whole grey stack in float32 and its working copies (labels, filters):
            # ~32 bytes a voxel measured at the peak (tracemalloc), whatever the photos' depth
            "suggest": 500 + 40 * self.n_slices(sp) * self.slice_mpx(sp),
            # the slab's planes and their stack, plus photos in flight
            "volume_slab": 500 + 3 * slab_mb + 20 * slice_mb + trained,
            # the features of every slice it reads (the stroked ones and their neighbours ±2)
            "segment_train": 500 + 120 * slice_mb * min(self.n_slices(sp), 15),
            # streamed from the slab stores into the OME-Zarr, its levels and the exports
            "volume": 600 + 4 * largest_slab_mb,
            "threshold": 700 + 3 * largest_slab_mb,
            # the volume is read in slabs of mesh.SLAB_VOXELS (16 M voxels; f^3 times that through the
            # average-down), the mesh is held whole: ~130 bytes a face, a surface that grows as the
            # volume over f^2 (measured: 480 MiB for a 1.1 GB volume with 1.1 M faces)
            "mesh": 800 + 16 * (f ** 3 + 4) + 3 * volume_mb / f ** 2,
            "xray": 600 + 8 * volume_mb,
            "objects": 1000 + 200 * len(self.recons(sp)),
            "viewer_page": 1500 + 4 * slice_mb,
        }

    def runtime_min(self, rule: str, name: str, slab: str | None = None) -> int:
        """Wall time (minutes) to ask the cluster for, from the number of slices of the job
        (its slab's, for the slab jobs) and the photo size (rates measured on 1000x800 photos,
        2.4 MB, with a safety margin)."""
        if rule == "simulate":
            return 5 + self.config["simulate"][name]["n_slices"] // 20
        if rule in ("tomo_volume", "tomo_video"):
            return 5 + int(self.tomo_mb(name) // (200 if rule == "tomo_volume" else 500))
        # photos (of 2.4 MB) per minute
        per_minute = {"register_datum": 60, "register_fit": 60, "register_plan": 600, "register_warp": 60,
                      "register": 600, "video": 100, "templates": 60, "suggest": 60, "volume_slab": 60, "volume": 300,
                      "threshold": 300, "mesh": 50, "xray": 50, "viewer_page": 100, "segment_train": 10}
        base = {"mesh": 10, "xray": 10, "viewer_page": 10}.get(rule, 5)
        photos = self.slab_slices(name, slab) * max(1.0, self.slice_mb(name) / 2.4)
        return base + int(photos // per_minute[rule])

    # ------------------------------------------------------------------ slabs

    def slab_size(self, sp: str) -> int:
        """Slices per slab (``scale.slab_slices``), rounded up to a multiple of the specimen's
        ``volume.z_factor`` so that no z block of the volume straddles two slabs."""
        zf = int(self.params[sp]["volume"]["z_factor"])
        return -(-int(self.config["scale"]["slab_slices"]) // zf) * zf

    def slabs(self, sp: str) -> list[str]:
        """The slab wildcards of a photo specimen (``0000``, ``0001``, ...): one registration
        and one volume job each."""
        n = max(1, self.n_slices(sp))
        return [f"{k:04d}" for k in range(-(-n // self.slab_size(sp)))]

    def slab_positions(self, sp: str, slab: str) -> range:
        """The stack positions (0-based, dropped slices included) of one slab."""
        s = self.slab_size(sp)
        k = int(slab)
        return range(k * s, min((k + 1) * s, self.n_slices(sp)))

    def slab_outputs(self, sp: str, path, **fields) -> list[str]:
        """One path per slab of ``sp``, in stack order: ``path(sp, slab=..., **fields)`` of a
        :mod:`grindstack.layout` function — the inputs of the jobs that gather the slabs."""
        return [path(sp, slab=slab, **fields) for slab in self.slabs(sp)]

    def volume_slab_bounds(self, sp: str, slab: str) -> list[int | None]:
        """``[a, b]`` of a volume slab in the volume's stack positions; the last slab's ``b`` is
        None (to the end): with ``discovery.allow_gaps`` the missing numbers are positions too
        (filled from their neighbours), so the stack can be longer than the photo count."""
        r = self.slab_positions(sp, slab)
        return [r.start, None if slab == self.slabs(sp)[-1] else r.stop]

    def _slice_names(self, sp: str) -> tuple[str, ...] | None:
        """The photos' slice names in stack order, or None while unknown (simulated photos not
        made yet, or a folder the register job will refuse with its own error)."""
        if self.simulated_source(sp) is not None:  # the simulator's names (simulate.py), known before it runs
            return tuple(f"slice_{k + 1:04d}" for k in range(self.n_slices(sp)))
        disc = self.params[sp]["discovery"]
        try:
            slices = gio.discover_slices(Path(self.specimens[sp]["raw_dir"]), order=disc["order"],
                                         allow_gaps=disc["allow_gaps"])
        except (gio.InputError, OSError):
            return None
        return tuple(s.name for s in slices)

    def slab_mask_inputs(self, sp: str, recon: str, slab: str) -> list[str]:
        """The retouch masks a volume slab reads: those of its slices (every mask of the
        reconstruction while the slice names are not known yet), so that editing one mask
        reruns one slab; from a folder that interpolates (:meth:`mask_folders`), also the
        nearest key mask before and after them (a key mask reruns the slabs it reaches)."""
        names = self.slice_names(sp)
        dropped = self.dropped_slices(sp)
        if names is None or dropped is None or self.params[sp]["discovery"]["allow_gaps"]:
            return self.mask_inputs(sp, recon)  # names unknown, or gaps shift the volume's positions: all masks
        positions = [i for i in self.slab_positions(sp, slab) if i < len(names)]
        inside = {names[i] for i in positions}
        # a slice dropped by the corrections is filled from its nearest kept neighbours (the
        # volume's own rule, gio.fill_positions), which may lie beyond the slab's edge: their
        # masks are read by this slab too
        kept = [n for n in names if n not in dropped]
        sources = gio.fill_positions(len(names), [i for i, n in enumerate(names) if n in dropped])
        inside |= {kept[k] for i in positions for k in sources[i][1:] if k is not None}
        out = []
        for folder, interpolate in self.mask_folders(sp, recon):
            files = list_masks(folder)
            wanted = set(inside) | (self._key_neighbours(files, names, dropped, inside) if interpolate else set())
            # a mask named like no slice goes to every slab: its job refuses it, naming the file
            out += [f for f in files if Path(f).stem in wanted or Path(f).stem not in set(names)]
        return out

    @staticmethod
    def _key_neighbours(files: list[str], names, dropped, inside: set[str]) -> set[str]:
        """The key slices (masks of kept slices) a slab's slices ``inside`` are interpolated
        between: for each of them without a mask, the nearest key before and after it."""
        where = {n: i for i, n in enumerate(names)}
        keys = sorted(where[Path(f).stem] for f in files if Path(f).stem in where and Path(f).stem not in dropped)
        out = set()
        for p in sorted(where[n] for n in inside if n not in dropped):
            k = bisect.bisect_left(keys, p)
            if k < len(keys) and keys[k] == p:
                continue  # a key: its own mask
            if 0 < k < len(keys):
                out |= {names[keys[k - 1]], names[keys[k]]}
        return out

    def interpolates(self, sp: str) -> bool:
        """Whether the specimen's own retouch masks are key slices to interpolate between
        (``retouch.interpolate``)."""
        return bool(self.config["retouch"].get("interpolate", False))

    def mask_folders(self, sp: str, recon: str) -> list[tuple[Path, bool]]:
        """The mask folders of a reconstruction, each with whether it interpolates: the
        specimen's (``retouch.interpolate``), then the dissection's (its ``interpolate``)."""
        out = [(self.mask_dir(sp), self.interpolates(sp))]
        d = self.dissection(sp, recon)
        if d and d.get("mask_dir"):
            out.append((Path(d["mask_dir"]), bool(d.get("interpolate", False))))
        return out

    # ------------------------------------------------------------------ reconstructions

    def recons(self, sp: str) -> list[str]:
        """Reconstructions of a specimen: the whole one and its named dissections."""
        return ["whole"] + list(self.config["dissections"].get(sp, {}))

    def dissection(self, sp: str, recon: str) -> dict | None:
        """The dissection's definition (with its name), or None for the whole specimen."""
        if recon == "whole":
            return None
        d = {k: v for k, v in self.config["dissections"][sp][recon].items() if k != "colour"}  # colour: display only
        d["name"] = recon
        return d

    def segment_model(self, sp: str) -> list[str]:
        """A trained specimen's model and its training record (``segment_train``), which its
        volume slabs read; none for ``segment.method: threshold``."""
        if self.params[sp]["segment"]["method"] != "trained":
            return []
        return [layout.segment_model(sp), layout.segment_training(sp)]

    def mask_dir(self, sp: str) -> Path:
        """The folder of a specimen's retouch masks (user data, never written)."""
        return Path(self.config["retouch"]["dir"]) / sp

    def mask_inputs(self, sp: str, recon: str) -> list[str]:
        """The retouch masks of a reconstruction: the specimen's, plus the dissection's own."""
        return [f for folder, _ in self.mask_folders(sp, recon) for f in list_masks(folder)]

    def keep_radius_vox(self, sp: str) -> int:
        """The mesh's vertices lie within about ``mesh.downsample`` voxels of the voxels they
        came from: the X-ray keeps the pieces within that radius of the mesh."""
        return max(1, int(self.params[sp]["mesh"]["downsample"]))

    # ------------------------------------------------------------------ assemblies

    def assembly_part_specs(self, asm: str) -> list[tuple[int, dict, str, str]]:
        """``(index, config entry, specimen, recon)`` of each part of an assembly."""
        return [(i, p, *parse_part(p["part"])) for i, p in enumerate(self.config["assemblies"][asm]["parts"])]

    def assembly_parts(self, asm: str) -> list[dict]:
        """The parts of an assembly as the assemble and render jobs take them: name, placement,
        colour, channel, units and the files each is made from (``volume_tif`` and
        ``threshold_json`` for the parts joined at the split, else None)."""
        parts = []
        for i, p, sp, recon in self.assembly_part_specs(asm):
            placement = part_placement(i, p)
            joined = i == 0 or placement == "auto"
            parts.append({
                "name": sp if recon == "whole" else f"{sp}-{recon}",
                "specimen": sp,
                "recon": recon,
                "placement": placement,
                "colour": p.get("colour"),
                "channel": self.params[sp]["volume"]["channel"],
                **self.params[sp]["units"],
                "mesh_ply": layout.mesh(sp, recon),
                "transforms_tsv": layout.transforms(sp),
                "slices_dir": layout.registered_slices(sp),
                "volume_tif": layout.volume_tif(sp, recon) if joined else None,
                "volume_json": layout.volume_json(sp, recon) if joined else None,
                "threshold_json": layout.threshold(sp) if joined else None,
            })
        return parts

    def assembly_part_inputs(self, asm: str) -> dict[str, str]:
        """The files of :meth:`assembly_parts`, as named inputs of the assemble rule (``mesh0``,
        ``volume0`` ...): the joined parts' volumes, their JSON and the threshold included."""
        keys = {"mesh_ply": "mesh", "transforms_tsv": "transforms", "slices_dir": "slices", "volume_tif": "volume",
                "volume_json": "volume_json", "threshold_json": "threshold"}
        return {f"{name}{i}": part[key] for i, part in enumerate(self.assembly_parts(asm))
                for key, name in keys.items() if part[key] is not None}

    def assembly_xray_inputs(self, asm: str) -> dict[str, str]:
        """The placement, the placed parts, and each part's volume and threshold."""
        files = {"placement": layout.placement(asm), "parts": layout.placed_parts(asm)}
        for i, _, sp, recon in self.assembly_part_specs(asm):
            files[f"volume{i}"] = layout.volume(sp, recon)
            files[f"volume_json{i}"] = layout.volume_json(sp, recon)  # its average-down origin
            if self.config["render"]["xray_mode"] == "fossil":  # mean and max show the whole grey volume
                files[f"threshold{i}"] = layout.threshold(sp)
        return files

    def assembly_mesh_params(self, asm: str) -> dict:
        """The joined model is meshed with the reference (first) part's mesh settings."""
        return self.params[self.assembly_part_specs(asm)[0][2]]["mesh"]

    # ------------------------------------------------------------------ renders

    def render_params(self) -> dict:
        """The turntable's settings: ``render`` without the X-ray's ``xray_*`` keys (the
        preset supplies resolution and samples unless the config sets them)."""
        return {k: v for k, v in self.config["render"].items() if not k.startswith("xray_")}

    def xray_params(self) -> dict:
        """The X-ray's settings; its frames, angles and size are the turntable's."""
        r = self.config["render"]
        return {
            "frames": r["frames"],
            "fps": r["fps"],
            "mode": r["xray_mode"],
            "gamma": r["xray_gamma"],
            "colormap": r["xray_colormap"],
            "axis": r["axis"],
            "elevation_deg": r["elevation_deg"],
            "direction": r["direction"],
            # the turntable's size: render.resolution, else the preset's (made even)
            "resolution": list(resolve_preset(r["preset"], {"resolution": r.get("resolution")})["resolution"]),
        }

    def xray_inputs(self, sp: str, recon: str) -> dict[str, str]:
        """The volume; in fossil mode also the threshold and the mesh (its pieces and framing)."""
        files = {"vol": layout.volume(sp, recon), "volume_json": layout.volume_json(sp, recon)}
        if self.config["render"]["xray_mode"] == "fossil":
            files["threshold"] = layout.threshold(sp)
            files["mesh"] = layout.mesh(sp, recon)
        return files

    # ------------------------------------------------------------------ targets

    def all_targets(self) -> list[str]:
        """Everything ``rule all`` makes: per specimen, per reconstruction, per assembly."""
        t = []
        for sp in self.specimens:
            if sp not in self.tomo:  # a tomographic input is not registered
                t.append(layout.transforms(sp))
            t += [layout.slice_video(sp), layout.threshold(sp)]
            if self.params[sp]["video"]["raw"] and sp not in self.tomo:
                t.append(layout.raw_video(sp))
            for r in self.recons(sp):
                t += [f(sp, r) for f in (layout.mesh_stats, layout.turntable, layout.xray, layout.side_by_side)]
            t.append(layout.specimen_qc(sp))
        t.append(layout.qc_page())
        for asm in self.config["assemblies"]:
            t += [f(asm) for f in (layout.placement, layout.assembly_turntable, layout.assembly_xray,
                                   layout.assembly_side_by_side)]
        return t + self.viewer_targets()

    # ------------------------------------------------------------------ viewer

    def viewer_targets(self) -> list[str]:
        """The viewer pages: one per specimen and one per assembly."""
        return ([layout.viewer_page(sp) for sp in self.specimens]
                + [layout.assembly_viewer_page(a) for a in self.config["assemblies"]])

    def specimen_colours(self, sp: str) -> dict[str, list[float]]:
        """``{recon: linear RGB}`` of a specimen's objects: the whole in ``render.base_colour``,
        each dissection in its configured colour or the next colour of the palette."""
        given = {name: d.get("colour") for name, d in self.config["dissections"].get(sp, {}).items()}
        colours = object_colours(self.recons(sp), given, self.config["render"]["base_colour"])
        return {k: list(v) for k, v in colours.items()}

    def turntable_colours(self, sp: str, recon: str) -> list | None:
        """The turntable's colour of a dissection (None for the whole: ``render.base_colour``)."""
        return None if recon == "whole" else [self.specimen_colours(sp)[recon]]

    def viewer_page_inputs(self, sp: str) -> dict[str, str]:
        """The objects and the slices on the grinding plane: the registered photos, or the
        volume of a tomographic input (which is not registered)."""
        files = {"glb": layout.objects(sp)}
        if sp in self.tomo:
            files.update(volume=layout.volume(sp, "whole"), volume_json=layout.volume_json(sp, "whole"))
        else:
            files.update(slices=layout.registered_slices(sp), transforms=layout.transforms(sp))
        return files

    def assembly_viewer_inputs(self, asm: str) -> dict[str, str]:
        """The merged model, its placement, and every part's registered slices."""
        files = {"glb": layout.merged(asm), "placement": layout.placement(asm)}
        for i, part in enumerate(self.assembly_parts(asm)):
            files[f"slices{i}"] = part["slices_dir"]
            files[f"transforms{i}"] = part["transforms_tsv"]
        return files

    def assembly_viewer_runs(self, asm: str) -> list[dict]:
        """Each part's grinding run for the assembly's viewer: its slices and units."""
        return [{"specimen": part["specimen"], "slices_dir": part["slices_dir"],
                 "transforms_tsv": part["transforms_tsv"], **self.params[part["specimen"]]["units"]}
                for part in self.assembly_parts(asm)]

    # ------------------------------------------------------------------ checks before any job

    def check(self) -> None:
        """Every check that needs more than the schemas, before any job runs; the first
        problem raises :class:`~grindstack.io.InputError` naming the file and the fix."""
        self.check_outside_outputs()
        self.check_raw_dirs()
        self.check_names()
        for sp in self.tomo:
            self.check_tomo(sp)
        self.check_dissections()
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
                if has_markup(Path(path).name):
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
