"""The size of a project's specimens and the resources their jobs need: memory (MB) and
wall time (minutes) per rule, from one photo's header, the slab and the volume, so a cluster
run asks for what the data need.

Layer: workflow (inside :mod:`grindstack.project`; :class:`grindstack.project.Project` takes it in).
"""

from __future__ import annotations

from pathlib import Path

from grindstack import io as gio
from grindstack.params import SimulateParams
from grindstack.project.inputs import parse_part
from grindstack.tomo import probe_tomo

#: trained segmentation's shared features kept per slice (grindstack.segment.SliceFeatures): the
#: 15 float32 planes of an RGB slice (60 bytes a pixel), kept for slices of at most this many Mpx
#: (grindstack.segment.SHARED_CACHE_PX). Literals here, so that planning does not import the filter
#: bank (scipy.ndimage); tests/test_project.py checks them against the segment package.
SEG_SHARED_BYTES_PER_PX = 60
SEG_SHARED_CACHE_MPX = 2.5

__all__ = ["ProjectResources"]


class ProjectResources:
    """Sizes and resource models of :class:`grindstack.project.Project` (its config, sheet,
    params and slabs)."""


    def _specimen_shape(self, sp: str) -> tuple[int, int, int, int, int]:
        """(slices, height, width, channels, bytes per sample) from the sheet and the first
        photo's header: cheap, so a dry run on many specimens stays fast."""
        sim = self.simulated_source(sp)
        if sim is not None:
            s = self.config["simulate"][sim]
            n = s["n_slices"] if s.get("split", SimulateParams.split) == "none" else (s["n_slices"] + 1) // 2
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
        return int(self.photo_mem_models(name, slab)[rule])

    def _photo_mem_models(self, sp: str, slab: str | None) -> dict[str, float]:
        """:meth:`mem_mb` of the photo specimens' rules (MB), from one photo's size, the
        slab's volume and the specimen's volume."""
        slice_mb, volume_mb = self.slice_mb(sp), self.volume_mb(sp)
        slab_mb = self.slab_volume_mb(sp, slab)
        f = int(self.params[sp]["mesh"]["downsample"])
        largest_slab_mb = max(self.slab_volume_mb(sp, s) for s in self.slabs(sp))
        # segment.method trained: the feature pyramid (~16 bytes a pixel) and the photo of the 5 slices a
        # prediction (or the training reader) holds, plus a band of 200,000 pixels' 150 features and
        # its copies (measured VmHWM at 3000x2400 px: bench/results.md, "Trained segmentation: speed")
        # and, for slices of at most SEG_SHARED_CACHE_MPX, their shared features kept once computed
        mpx = self.slice_mpx(sp)
        shared = SEG_SHARED_BYTES_PER_PX * mpx if mpx <= SEG_SHARED_CACHE_MPX else 0
        trained = 5 * (16 * mpx + shared + slice_mb) + 400 if self.params[sp]["segment"]["method"] == "trained" else 0
        return {
            # photos in flight (one per thread, with their grey float copies) and the datum
            "register_datum": 500 + 40 * slice_mb,
            "register_fit": 500 + 40 * slice_mb,
            # every slice's coarse footprint (0.45 MB for a 3000x2400 photo: measured 720 MiB at 600 slices)
            "register_plan": 500 + 4 * slice_mb + self.n_slices(sp) * slice_mb / 40,
            "register_warp": 500 + 20 * slice_mb,
            "register": 500 + 4 * slice_mb,
            # the five phases in one process (a stack that fits one slab): the largest of them
            "register_single": 500 + 40 * slice_mb + self.n_slices(sp) * slice_mb / 40,
            "video": 400 + 10 * slice_mb,
            "templates": 400 + 10 * slice_mb,
            # suggest: the whole grey stack in float32 and its working copies (labels, filters):
            # ~32 bytes a voxel measured at the peak (tracemalloc), whatever the photos' depth
            "suggest": 500 + 40 * self.n_slices(sp) * self.slice_mpx(sp),
            # the slab's planes and their stack, plus photos in flight
            "volume_slab": 500 + 3 * slab_mb + 20 * slice_mb + trained,
            # the features of the last 5 slices it read (the stroked ones and their neighbours ±2)
            "segment_train": 500 + trained,
            # streamed from the slab stores into the OME-Zarr, its levels and the exports
            "volume": 600 + 4 * largest_slab_mb,
            "threshold": 700 + 3 * largest_slab_mb,
            # the volume is read in slabs of mesh.slabs.SLAB_VOXELS (16 M voxels; f^3 times that through the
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
                      "register": 600, "register_single": 30, "video": 100, "templates": 60, "suggest": 60, "volume_slab": 60, "volume": 300,
                      "threshold": 300, "mesh": 50, "xray": 50, "viewer_page": 100, "segment_train": 10}
        base = {"mesh": 10, "xray": 10, "viewer_page": 10}.get(rule, 5)
        photos = self.slab_slices(name, slab) * max(1.0, self.slice_mb(name) / 2.4)
        return base + int(photos // per_minute[rule])
