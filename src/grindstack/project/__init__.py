"""The project a run works on: the validated config and specimen sheet, and what the workflow
derives from them — each specimen's raw inputs and their identity, its size and the resources
its jobs need, its reconstructions and masks, the assemblies' part lists, the render settings
and the targets of ``rule all``.

The Snakefile's ``common.smk`` builds one :class:`Project` and keeps only the wiring (input
functions and wildcard constraints); everything here is plain Python, tested without
Snakemake (``tests/test_project.py``). Paths are relative to the workflow folder, outputs under
``results/`` (from :mod:`grindstack.layout`). The package's modules: ``inputs`` (raw folders,
fingerprints, masks, names), ``resources`` (sizes, memory and time models), ``checks`` (before
any job); this ``__init__`` the :class:`Project` itself.

Layer: the top of the package (beside the rule scripts): it may import any stage module.
"""

from __future__ import annotations

import bisect
import functools
import hashlib
import os
from pathlib import Path

from grindstack import config as gcfg
from grindstack import io as gio
from grindstack import layout
from grindstack.palette import object_colours
from grindstack.params import (
    DiscoveryParams,
    DissectionParams,
    RetouchParams,
    read_corrections,
    resolve_preset,
)
from grindstack.project.checks import ProjectChecks
from grindstack.project.inputs import (
    TIFF_SUFFIXES,
    fingerprint,
    list_masks,
    list_raw_folder,
    parse_part,
    part_placement,
)
from grindstack.project.resources import ProjectResources
from grindstack.tomo import source_files

__all__ = ["Project", "parse_part", "part_placement", "fingerprint", "list_raw_folder", "list_masks"]


class Project(ProjectChecks, ProjectResources):
    """The config and sheet of one run and everything derived from them (its sizes and
    resource models in :class:`~grindstack.project.resources.ProjectResources`, its checks
    before any job in :class:`~grindstack.project.checks.ProjectChecks`).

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
        gio.set_max_image_mpx((config.get("discovery") or {}).get("max_image_mpx", DiscoveryParams.max_image_mpx))
        self.params = {sp: gcfg.specimen_params(config, row) for sp, row in specimens.items()}
        #: tomographic inputs (DICOM series, NIfTI, NRRD, signed/float TIFF): read once into the
        #: volume by the tomo_volume rule; the photo rules never see them
        self.tomo = {sp: self.params[sp]["tomo"] for sp in specimens if self.params[sp]["tomo"]}
        self.raw_listing = functools.cache(self._raw_listing)
        self.specimen_shape = functools.cache(self._specimen_shape)
        self.raw_slice_count = functools.cache(self._raw_slice_count)
        self.slice_names = functools.cache(self._slice_names)
        self.dropped_slices = functools.cache(self._dropped_slices)
        # the same for every job of a specimen within a run (a dry run of 50 specimens asks
        # them ~1,000 times each)
        self.mask_plan = functools.cache(self._mask_plan)
        self.raw_digest = functools.cache(self._raw_digest)
        self.photo_mem_models = functools.cache(self._photo_mem_models)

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

    def raw_folder(self, sp: str) -> str:
        """The registration rules' input: the simulate output folder, or the raw_dir itself (the
        folder of the photos, or the multi-page TIFF), not its photos one by one — each input
        file costs Snakemake ~0.1 ms per job at DAG time (50 specimens x 600 photos: 4 of 12 CPU
        s of a dry run). A photo added, removed or renamed changes the folder's time and the
        ``raw_digest`` param, a photo replaced (even by an older copy) the ``raw_digest``: either
        reruns the registration (Snakemake's ``params`` trigger, on by default and in every
        profile)."""
        sim = self.simulated_source(sp)
        return layout.simulated(sim) if sim is not None else str(self.specimens[sp]["raw_dir"])

    def _raw_digest(self, sp: str) -> str:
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

    def registers_in_one_job(self, sp: str) -> bool:
        """Whether the photo stack of ``sp`` registers in one job (rule ``register_single``, the
        five phases in one process) instead of five phases of jobs: when it fits one slab, or
        holds at most ``scale.one_job_mpx`` megapixels in all (measured: 60 photos of 640×512
        in one job 3.7 CPU s, in the seven phase jobs 9 CPU s and 22 s of job time, each job's
        start-up ~1 s)."""
        if len(self.slabs(sp)) == 1:
            return True
        return self.n_slices(sp) * self.slice_mpx(sp) <= float(self.config["scale"]["one_job_mpx"])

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
        if self.simulated_source(sp) is not None:  # the simulator's names (grindstack.simulate), known before it runs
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
        folders = [(folder, interpolate, list_masks(folder)) for folder, interpolate in self.mask_folders(sp, recon)]
        if not any(files for _, _, files in folders):
            return []  # no masks (most specimens): the slice names are not needed
        plan = self.mask_plan(sp)
        if plan is None:  # names unknown, or gaps shift the volume's positions: all masks
            return [f for _, _, files in folders for f in files]
        names, name_set, kept, sources = plan
        dropped = self.dropped_slices(sp)
        positions = [i for i in self.slab_positions(sp, slab) if i < len(names)]
        inside = {names[i] for i in positions}
        # a slice dropped by the corrections is filled from its nearest kept neighbours (the
        # volume's own rule, gio.fill_positions), which may lie beyond the slab's edge: their
        # masks are read by this slab too
        inside |= {kept[k] for i in positions for k in sources[i][1:] if k is not None}
        out = []
        for _, interpolate, files in folders:
            wanted = set(inside) | (self._key_neighbours(files, names, dropped, inside) if interpolate else set())
            # a mask named like no slice goes to every slab: its job refuses it, naming the file
            out += [f for f in files if (stem := Path(f).stem) in wanted or stem not in name_set]
        return out

    def modality_slabs(self, sp: str) -> list[str]:
        """The registration slabs of the stack's first and middle kept slices, which every volume
        slab reads (it settles the modality from them): register_warp runs them and their
        partners (:meth:`volume_slab_sources`) first (its ``priority``); every slab where the
        names or dropped slices are unknown."""
        plan = self.mask_plan(sp)
        if plan is None or not plan[2]:
            return self.slabs(sp)
        names, _, kept, _ = plan
        return sorted(self._slabs_of(sp, {names.index(kept[0]), names.index(kept[len(kept) // 2])}))

    def volume_slab_sources(self, sp: str, slab: str) -> list[str]:
        """The registration slabs (wildcards, in order) whose registered slices a volume slab
        reads: its own, :meth:`modality_slabs` and those of the kept neighbours that fill its
        dropped slices; every slab where the names or dropped slices are unknown, or gaps shift
        the positions. So a volume slab of a stack registered slab by slab runs as soon as
        these are warped, while their slices are still in the page cache, instead of after the
        whole stack's registration (``volume`` waits for its checks: crop.json). Slabs go in
        pairs (``0000`` with ``0001``, ...): each also waits for its partner's warp. That was
        sized for a two-thread register_warp (two one-thread slabs filled the cores it held);
        the warps now take one core each, and the pairs are kept as the 600-slice run measured
        them (bench/results.md, 2026-12-24) — whether they still pay is not measured."""
        plan, slabs = self.mask_plan(sp), self.slabs(sp)
        if plan is None or not plan[2]:
            return slabs
        names, _, kept, sources = plan
        own = [i for i in self.slab_positions(sp, slab) if i < len(names)]
        fill = {names.index(kept[k]) for i in own for k in sources[i][1:] if k is not None}
        partner = [s for s in slabs if int(s) == int(slab) ^ 1]
        return sorted(set(self.modality_slabs(sp)) | self._slabs_of(sp, {*own, *fill}) | set(partner))

    def _slabs_of(self, sp: str, positions) -> set[str]:
        slabs, size = self.slabs(sp), self.slab_size(sp)
        return {slabs[min(i // size, len(slabs) - 1)] for i in positions}

    def _mask_plan(self, sp: str) -> tuple[tuple[str, ...], frozenset[str], list[str], list] | None:
        """What every slab's :meth:`slab_mask_inputs` of ``sp`` shares (computed once per run
        through ``self.mask_plan``): the slice names, their set, the kept names and each
        position's fill sources (:func:`grindstack.io.fill_positions`); None where the names or
        the dropped slices are unknown, or gaps shift the volume's positions."""
        names = self.slice_names(sp)
        dropped = self.dropped_slices(sp)
        if names is None or dropped is None or self.params[sp]["discovery"]["allow_gaps"]:
            return None
        kept = [n for n in names if n not in dropped]
        sources = gio.fill_positions(len(names), [i for i, n in enumerate(names) if n in dropped])
        return names, frozenset(names), kept, sources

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
        return bool(self.config["retouch"].get("interpolate", RetouchParams.interpolate))

    def mask_folders(self, sp: str, recon: str) -> list[tuple[Path, bool]]:
        """The mask folders of a reconstruction, each with whether it interpolates: the
        specimen's (``retouch.interpolate``), then the dissection's (its ``interpolate``); an
        object of ``segment.objects`` has the specimen's (its strokes are forced into it)."""
        out = [(self.mask_dir(sp), self.interpolates(sp))]
        d = self.dissection(sp, recon)
        if d and d.get("mask_dir"):
            out.append((Path(d["mask_dir"]), bool(d.get("interpolate", DissectionParams.interpolate))))
        return out

    # ------------------------------------------------------------------ reconstructions

    def recons(self, sp: str) -> list[str]:
        """Reconstructions of a specimen: the whole one, its named dissections and the objects
        of ``segment.objects`` (trained specimens)."""
        return ["whole"] + list(self.config["dissections"].get(sp, {})) + list(self.objects(sp))

    def objects(self, sp: str) -> dict[str, str]:
        """``{name: "#RRGGBB"}``: the objects of a trained specimen's strokes (``segment.objects``),
        each a reconstruction; none for ``segment.method: threshold`` (and tomographic inputs)."""
        seg = self.params[sp]["segment"]
        return dict(seg["objects"]) if seg["method"] == "trained" and sp not in self.tomo else {}

    def segment_object(self, sp: str, recon: str) -> str | None:
        """The object whose class probability a reconstruction's volume is, or None (the
        fossil's: the whole specimen and its dissections)."""
        return recon if recon in self.objects(sp) else None

    def dissection(self, sp: str, recon: str) -> dict | None:
        """The dissection's definition (with its name), or None for the whole specimen and an
        object (its volume is the whole stack's)."""
        if recon == "whole" or recon in self.objects(sp):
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
        each dissection in its configured colour or the next colour of the palette, each object
        of ``segment.objects`` in its stroke colour."""
        given = {name: d.get("colour") for name, d in self.config["dissections"].get(sp, {}).items()}
        given.update(self.objects(sp))
        colours = object_colours(self.recons(sp), given, self.config["render"]["base_colour"])
        return {k: list(v) for k, v in colours.items()}

    def turntable_colours(self, sp: str, recon: str) -> list | None:
        """The turntable's colour of a dissection or object (None for the whole: ``render.base_colour``)."""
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
