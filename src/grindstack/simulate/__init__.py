"""Synthetic serial-grinding runs: the demo data and the test oracle of grindstack.

A phantom fossil (a trilobite-like shell with genal spines, plus a thin curving
graptolite-like tube) is defined analytically in millimetres, so it can be voxelised at
any pixel size and slice spacing.  It sits in a sawn nodule block (matrix) set in dark
resin; each grinding step is "photographed" with everything the real method fights:
random rigid jitter of the photo, lighting drift, vignetting, defocus, sensor noise, a
light reduction halo, translucent calcite that shows a ghost of the fossil a few slices
deeper, and stray dark grains in the matrix.

``scenario`` (see *Scenarios* below) picks what the photos look like: ``"demo"`` (the
above; byte-identical to what it always was for a seed), or one of the ways real stacks
differ (issue #14): ``"blockface"`` (a large pink specimen, a :class:`SolidPhantom`, in a
clear embedding block with rough curved sides, a moving numbered card, a dark frame border,
no fiducial corner), ``"filled"`` (a solid fossil filling most of the block), ``"tube"``
(the demo plus a separate thin helical tube), ``"uneven"`` (the demo under strong uneven
lighting), ``"artefacts"`` (the demo's fossil with the seed paper's three artefacts at
strengths where one threshold fails, issue #27) and ``"spines"`` (the demo with six thin
spines and the thin tube: the mesh-fidelity phantom).  Each writes its own extra truth; scenario-only random draws come from their own
streams, so ``"tube"`` and ``"uneven"`` keep the demo's fossil, blocks and jitter.

Frames and conventions
----------------------
* Physical (phantom) coordinates ``(X, Y, Z)`` in mm are those of the *part's* ideal frame
  (for ``split="none"``: of the whole run): ``X = x * pixel_size``, ``Y = y * pixel_size``
  where ``(x, y)`` are pixel coordinates (column, row) of the ideal, un-jittered photo;
  ``Z`` is the grinding depth.  The whole nodule is sampled on planes
  ``Z_j = j * slice_spacing`` for ``j = 0 .. n_slices - 1`` ("whole planes").
* ``split="pair"``: the nodule is split between whole planes ``j_s - 1`` and ``j_s``
  (``j_s = n_slices // 2``).  The **part** photographs planes ``j_s, j_s + 1, ...``
  (slice ``k`` = plane ``j_s + k``, grinding towards +Z); the **counterpart** is turned
  over and photographs planes ``j_s - 1, j_s - 2, ...`` (slice ``k`` = plane
  ``j_s - 1 - k``, grinding towards -Z), mounted in its own resin block: its photos are
  mirror images of the part's, rotated and shifted.
* Every run's ideal voxel ``(x, y, k)`` maps into the part's ideal voxel frame by its
  :class:`Placement` (identity for the part and for a ``"whole"`` run)::

      x' = (W - 1) - x   if mirror_x else x          (mirror about the image centre column)
      (x_p, y_p) = R(rotation_deg) @ ((x', y) - c) + c + translation_px
      k_p = z_sign * k + z_offset_slices            (counterpart: k_p = -k - 1)

  with ``c = ((W - 1) / 2, (H - 1) / 2)`` and ``R`` the rotation of
  :mod:`grindstack.geometry` (positive = clockwise on screen).  ``truth.json`` stores
  these numbers under ``"placement"`` plus the equivalent 4x4 matrices
  ``matrix_voxel`` (acting on ``(x, y, k, 1)``, result in part voxels) and
  ``matrix_mm`` (acting on ``(x * px, y * px, k * dz, 1)`` in mm, result in the part's mm
  frame -- the frame of grindstack meshes).  Negative part slice indices lie on the
  counterpart side of the split; ``whole_fossil.npz`` covers part slices
  ``first_part_slice .. n_part - 1`` (``first_part_slice = -j_s``).
* Photo ``i`` of a run shows the ideal slice ``i`` moved by the jitter ``J_i``
  (:class:`grindstack.geometry.Rigid`, about the image centre): an ideal point ``p``
  appears at ``J_i(p)``.  ``jitter.tsv`` holds exactly the ``J_i`` that were applied.

Outputs of :func:`simulate_run` (``<run>`` is ``part`` and ``counterpart``, or ``whole``)::

    out_dir/simulation.json            all parameters (inputs, phantom, runs, placements)
    out_dir/whole_fossil.npz           "fossil": bool (n_slices, H, W) in the part frame,
                                       "first_part_slice": part slice index of row 0
    out_dir/<run>/photos/slice_0001.<fmt> ...   8-bit RGB photos (bmp 24-bit, png, jpg)
    out_dir/<run>/truth/fossil.npz     "fossil": bool (n, H, W), ideal frame, row k = photo k
    out_dir/<run>/truth/jitter.tsv     slice (0-based), file, angle_deg, dx_px, dy_px
    out_dir/<run>/truth/truth.json     see :func:`simulate_run`
    out_dir/<run>/truth/thin_tube.npz  scenario "tube": "tube": bool (n, H, W), the thin tube alone

truth.json
----------
Each run's ``truth/truth.json`` holds: ``run``, ``run_index``, ``seed``,
``pixel_size_um``, ``slice_spacing_um``, ``width``, ``height``, ``n_slices``,
``image_format``, ``files`` (photo names, slice order), ``whole_planes``
(``{"first", "step"}``: whole-nodule plane of slice k is ``first + step * k``),
``fiducial`` (``corner`` name, ``corner_xy_px`` in the ideal frame,
``edge_directions``: unit vectors along the two polished edges away from the corner
-- first the top/bottom edge, then the left/right one --, ``edge_lengths_px``,
``tilt_deg``), ``block`` (the full block description incl. rough sides),
``stray_grains`` (list of ``centre_xy_px``, ``radius_px``, ``slices`` [first, last]
inclusive), ``halo`` (ellipsoid, see :func:`halo_mask`), ``placement`` (see
:class:`Placement`; identity for part/whole), ``lighting`` (per-slice RGB gains),
``blur_sigma_px`` (per slice), ``max_shift_px``, ``max_angle_deg``, ``ghost``.

Scenarios
---------
Every non-demo truth.json (and simulation.json) holds ``scenario``.

* ``"blockface"`` (``split="none"`` only): block-face photos of a large pink/red/white
  solid specimen (a :class:`SolidPhantom`) in a clear white-bluish embedding block
  with rough, curved sides and no polished corner; a dark photo-frame border fixed
  to the sensor; a white card with the slice number in dark digits that moves up to
  ``BF_CARD_MOVE_PX`` (and 1.5 deg) on its own; camera jitter of at most
  ``BF_MAX_SHIFT_PX`` / ``BF_MAX_ANGLE_DEG``.  Truth keys: ``fiducial`` None,
  ``block`` (``kind: "blockface"``, see :func:`blockface_block_distance`),
  ``block_area_px`` and ``specimen_frame_fraction`` per slice, ``card`` (per photo:
  ``text``, ``centre_xy_px`` / ``angle_deg`` in the ideal frame,
  ``centre_photo_xy_px`` / ``photo_angle_offset_deg`` as photographed; see
  :func:`card_mask`), ``frame_border`` (``width_px``), ``contrast`` (per-channel
  means/stds of specimen and embedding, ``threshold_channel`` that separates them,
  ``specimen_darker``), ``halo`` None, ``stray_grains`` [].
* ``"filled"``: a solid, ribbed calcite-filled fossil that fills ~60-70 % of the
  block at its widest (the counterpart turns only 2-6 deg so it fits there too).
  Truth key ``fill`` (per slice ``block_area_px``, ``fossil_area_px``,
  ``fraction``; ``max_fraction``).
* ``"tube"``: the demo's fossil plus a thin helical tube (radius
  ``THIN_TUBE_RADIUS_PX``) beside it, >= 6 px from it in every plane.  Truth key
  ``thin_tube`` (``radius_px``/``radius_mm``, ``centreline_mm_part``,
  ``centreline_run_xyk`` (x, y px and slice k of this run), ``length_mm``,
  ``volume_mm3`` (whole tube, analytic), ``volume_mm3_in_run_voxels``,
  ``slices_present``, ``min_gap_px`` (to the rest of the fossil)) and
  ``truth/thin_tube.npz`` (``tube``: bool ``(n, H, W)``, a subset of ``fossil``).
* ``"spines"`` (issue #28): the demo's fossil with ``THIN_SPINES`` thin spines of radius
  ``THIN_SPINE_RADIUS_PX`` from inside the shell's thoracic margin outwards
  (:func:`_thin_spines`) and the thin helical tube of ``"tube"``, drawn smaller where they
  do not fit; no reduction halo (its ``strength`` is 0), so what the mesh misses is the
  mesh's and the threshold's doing.  Truth keys ``thin_tube`` (as ``"tube"``, with ``truth/thin_tube.npz``) and
  ``thin_spines`` (``radius_px``/``radius_mm``, ``count``, per spine
  ``centreline_mm_part`` and ``centreline_run_xyk``).
* ``"uneven"``: the demo with strong uneven lighting: a ramp of
  ``UNEVEN_GRADIENT`` (40 %: 0.8 .. 1.2) across the frame and a vignette of
  0.42-0.5 (the demo's: 0.14), both changing slowly from slice to slice.  Truth key
  ``uneven_lighting`` (``spec``, ``per_slice``; :func:`lighting_field` rebuilds
  the multiplicative field of each photo).
* ``"artefacts"``: the demo's fossil; a reduction halo (an ellipsoid over the cephalon
  side, ``halo["model"] == "uniform"``) bleaching matrix and fossil alike by
  ``1 - ART_HALO_KEEP`` in its core (the fossil keeps 40 % of its contrast); a translucent
  region (``artefacts["translucent"]``, an ellipse over the pygidium side) where the
  fossil 1, 2, 3 slices beneath shows at ``ART_GHOST_CONTRAST`` (40, 27, 15 %) of its
  contrast; dark bluish pyrite grains (``ART_PYRITE_RGB``, radius 1.5-3.5 px, 1-2 slices,
  a quarter touching the fossil: ``stray_grains[i]["touching"]``).  Truth key
  ``artefacts`` (the model, ``voxels`` per mask) and ``truth/artefacts.npz`` (see
  :func:`artefact_masks`).

Modules
-------
* :mod:`~grindstack.simulate.phantom`: the phantom fossils (:class:`Phantom`,
  :class:`SolidPhantom`), their signed distances, :class:`Placement` and a run's pixel grid.
* :mod:`~grindstack.simulate.photo`: the camera (jitter limits, blur, noise) and the demo's colours.
* :mod:`~grindstack.simulate.runs`: a simulation's sampling, a run's plan and photo log, the
  block, grains, halo and lighting drift, the keys that open the truth files.
* :mod:`~grindstack.simulate.artefacts`: scenario ``"artefacts"`` and its truth masks.
* :mod:`~grindstack.simulate.scenarios`: the layout of the demo-like runs and each scenario's fossil.
* :mod:`~grindstack.simulate.renderer`: the demo's ideal slices and their photos.
* :mod:`~grindstack.simulate.blockface`: scenario ``"blockface"``.
* :mod:`~grindstack.simulate.run`: :func:`simulate_run`, the entry.
* :mod:`~grindstack.simulate.truth`: reading the truth back (the test oracle).
"""

from grindstack.simulate.run import simulate_run

__all__ = ["simulate_run"]
