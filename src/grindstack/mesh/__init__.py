"""Isosurface meshes of a reconstructed volume, in millimetres.

Pipeline (:func:`mesh_specimen` runs all of it on files):

0. the volume is an ndarray (a TIFF read whole) or a lazy one read slab by slab
   (:func:`is_lazy`: an OME-Zarr level, ``zarr.Array``): every pass over its voxels (grey
   levels, occupancy box, boundary occupancy) reads slabs of :data:`SLAB_VOXELS`, so an
   OME-Zarr volume is never held whole; the files are the same bytes either way,
1. optional average-down of the volume (:func:`downsample_volume`; of a lazy volume a
   :class:`BlockMeanView`, averaged when read),
2. marching cubes at the threshold with the true anisotropic voxel spacing
   (:func:`isosurface`): vertex coordinates are ``(x, y, z)`` in mm =
   ``(column * sx, row * sy, slice * sz)``; faces wind counter-clockwise seen from
   outside (normals point out of the bright material). The volume is meshed in z-chunks
   cropped to the bounding box of above-threshold voxels (seams are welded exactly), so
   the memory needed is a small multiple of one chunk, not of the volume. With
   ``close_boundary`` the volume is padded by one voxel of background, so the surface is
   capped where the fossil meets the first/last ground slice or the crop's sides and the
   mesh is watertight (printable),
3. clean-up (:func:`clean_mesh`): islands enclosing less than ``min_island_mm3``, with
   fewer than ``min_island_faces`` faces or below ``min_island_fraction`` of the largest
   component's volume are removed, or only the ``keep_largest`` biggest components are
   kept,
4. shrink-free smoothing (:func:`smooth_mesh`, Taubin or HC Laplacian, pymeshlab),
5. decimation (:func:`decimate_mesh`, fast-simplification quadric collapse) with the
   surface deviation it introduced measured by pymeshlab's Hausdorff filter,
6. export (:func:`export_mesh`): binary PLY (optionally with vertex colours), binary
   STL, OBJ (all in mm) and glTF binary (``.glb``, :func:`export_glb`, several parts
   each with its own material).

glTF's unit is the metre and its up axis is +Y. The ``.glb`` vertex data are in mm in the
grindstack axes (accessor min/max therefore read in mm); every node carries
``scale = 0.001`` (mm -> m) and a rotation of -90 degrees about x (grindstack's +z, the
grinding direction, becomes glTF's +Y), so glTF viewers and Blender's importer show the
specimen upright and at its true size in metres.

The package's modules, in pipeline order: :mod:`~grindstack.mesh.slabs` (slab reads, grey
levels, average-down), :mod:`~grindstack.mesh.surface` (chunked marching cubes),
:mod:`~grindstack.mesh.measures` (area, volume, components, stats),
:mod:`~grindstack.mesh.islands` (clean-up), :mod:`~grindstack.mesh.checks` (quality checks),
:mod:`~grindstack.mesh.smoothing`, :mod:`~grindstack.mesh.decimation` (and the surface
deviation) and :mod:`~grindstack.mesh.pipeline` (:func:`mesh_volume`, :func:`mesh_specimen`).
This ``__init__`` holds the API the workflow and the other stages use (``__all__``), each name
loaded from its module on first use (:func:`grindstack.lazy_api`).
"""

from typing import TYPE_CHECKING

from grindstack import lazy_api

if TYPE_CHECKING:  # the API's names for readers and checkers; each is loaded on first use (below)
    from grindstack.mesh.decimation import decimate_mesh, point_surface_distances
    from grindstack.mesh.measures import compact_mesh, connected_components, face_area_volume, mesh_stats
    from grindstack.mesh.pipeline import mesh_specimen, mesh_volume
    from grindstack.mesh.surface import isosurface, level_for
    from grindstack.mesh.tube_level import tube_raise

__all__ = ["compact_mesh", "connected_components", "decimate_mesh", "face_area_volume", "isosurface", "level_for",
           "mesh_specimen", "mesh_stats", "mesh_volume", "point_surface_distances", "tube_raise"]

#: a caller imports only the modules of the names it takes (the viewer's decimation, the
#: simulator's isosurface: not the pipeline's OME-Zarr reader, clean-up and checks)
__getattr__, __dir__ = lazy_api(__name__, {
    "decimate_mesh": "decimation", "point_surface_distances": "decimation", "compact_mesh": "measures",
    "connected_components": "measures", "face_area_volume": "measures", "mesh_stats": "measures",
    "mesh_specimen": "pipeline", "mesh_volume": "pipeline", "isosurface": "surface", "level_for": "surface",
    "tube_raise": "tube_level"})
