"""Part and counterpart: several grinding runs of one split nodule merged into one model.

A nodule splits along the fossil; each half is ground separately, the counterpart from the
other side. :func:`assemble_parts` places every part's mesh in the frame of the first part
(the reference) and writes the merged model.

Frames
------
Every part's mesh is in its own frame, in mm: vertex ``(x, y, z) = (column * px, row * px,
stack_position * dz)`` of the part's registered, cropped slices; slice 0 (the first ground
surface, the split face) is at ``z = 0`` and ``z`` increases into the part. Each slice
stands for a slab of thickness ``dz`` centred on its plane, so the split face itself lies
at ``z = -dz / 2`` (where the mesh of a ``close_boundary`` volume is capped).

Placements (4x4 matrices acting on column vectors ``(x, y, z, 1)`` in mm, mapping the
part's frame into the reference part's frame):

``identity``
    The part's frame is the reference frame (the first part, normally).
manual ``{"mirror": "none"|"x"|"y"|"z", "rotate_deg": [rx, ry, rz], "translate_mm": [tx, ty, tz]}``
    ``M = T(t) @ Rz(rz) @ Ry(ry) @ Rx(rx) @ S(mirror)``: first the mirror (the named
    coordinate changes sign, about the origin), then the rotations about the *fixed*
    x, then y, then z axes through the origin (extrinsic x-y-z Euler angles in degrees,
    right-handed: a positive angle turns y towards z about x, z towards x about y, x
    towards y about z), then the translation in mm. A mirrored part has its triangles
    re-wound so that normals still point outwards. See :func:`manual_matrix`.
``auto``
    The first ground surfaces of this part and of the reference are the two faces of one
    split. The part's first registered slice, mirrored (it is seen from the other side)
    and resampled to the reference's pixel size, is registered to the reference's first
    registered slice by a rigid 2D transform searched over the full circle
    (:func:`match_faces`; with the second registered slices of both, the two faces are
    extrapolated to the split and matched where they show the fossil, which removes the
    bias of the slice spacing between the two first slices). The part is then turned
    over and put face to face with the reference:
    ``z' = -z - (dz_ref + dz_part) / 2 - gap_mm`` (its split face meets the reference's
    at ``z = -dz_ref / 2``, ``gap_mm`` of material lost in splitting between them), see
    :func:`face_to_face_matrix`. Optionally the in-plane placement is refined by a rigid
    2D ICP of the two meshes' walls near the contact plane (:func:`refine_seam_icp`),
    kept only if it lowers the seam mismatch.

2D match convention (``placement.json`` ``match_2d``): a point ``q`` (column, row) of the
part's first registered slice maps to the reference's first registered slice at
``p = R(angle_deg) @ Mx @ (s * q) + (dx_px, dy_px)`` in reference pixels, with
``s = pixel_size_part / pixel_size_ref``, ``Mx = diag(-1, 1)`` (the mirror, ``x -> -x``)
and ``R(a) = [[cos a, -sin a], [sin a, cos a]]`` about the origin (pixel (0, 0)'s
centre; ``y`` points down, so a positive angle turns clockwise on screen, as in
:mod:`grindstack.geometry`).

Face match
----------
:func:`match_faces` finds that match in six steps:

1. Both slices become :func:`face_image` (inverted red, background removed); the part's
   is resampled to the reference's pixel size (:func:`rescale_to_pixel_size`) and
   mirrored (columns reversed) (:func:`_face_pair`).
2. Coarse search on average-downs of about ``coarse_size_px``: every ``coarse_step_deg``
   over 360 degrees, the rotated image is correlated with the reference by masked
   normalised cross-correlation over all shifts (scikit-image's masked FFT correlation,
   overlap at least ``overlap_ratio``); the two images may differ in size
   (:func:`_coarse_search`).
3. The ``n_candidates`` best angle peaks (at least :data:`PEAK_SEPARATION_DEG` apart,
   scoring at least :data:`CANDIDATE_FRACTION` of the best; :func:`_angle_peaks`) are
   refined by maximising the NCC (cubic-spline resampling, Nelder-Mead over the angle
   about the matched pixels' centroid and the shift; :func:`_refine`) on average-downs
   of about :data:`MEDIUM_SIZE_PX`.
4. With the next registered slices (``reference_next_rgb``, ``part_next_rgb``), each is
   then refined at full resolution between the two faces extrapolated linearly to ``e``
   slice spacings in front of their first slices (:func:`face_depth_images`; the same
   ``e`` for both, fitted in ``extrapolation_slices`` with the angle and shift) and
   over the pixels where either first slice shows the fossil (:func:`_structure_mask`
   of both, the part's placed by the medium match; :func:`_extrapolated_match`). The
   first slices are not the split plane but lie one slice spacing apart across it, and
   each shows translucent ghosts of the slices behind it, on opposite sides of the
   split: the fossil's change with depth biases a match of the first slices (mostly its
   angle), and so does the rest of the faces (matrix texture, grains, block edges),
   which differs between the two halves. Extrapolated, both faces stand for the same
   plane. This match is kept only if the two faces change alike with depth
   (:func:`_depth_consistency` at least :data:`DEPTH_CONSISTENCY_MIN`; not so where, say,
   a reduction halo appears in one next slice, or the fossil changes faster than
   linearly from slice to slice).
5. Otherwise (or without the next slices) the whole first-slice face images are
   matched at full resolution, as they are (``e = 0``).
6. The candidate with the best NCC of the two first-slice face images over their whole
   overlap under its full-resolution match wins; that NCC is ``ncc``
   (:func:`_face_match_result`).

Merged model
------------
Each half's own mesh is capped at its first ground slice (``close_boundary``); put face
to face, the two caps would lie inside the fossil and the area would count the split
twice. The reference and its ``auto`` parts are therefore joined in voxel space
(:func:`join_fields`, :func:`join_seams_mesh`): their volumes, normalised about their own
thresholds, go on one grid (the reference's voxels unchanged, each part resampled through
its placement, the slab between the two first slices interpolated between them) and are
meshed once, so the model is one closed surface that is capped only where one face alone
shows fossil. ``placement.json`` ``merged`` gives its area, volume and topology and, per
seam, the cap area of the halves' own meshes that is not in it and that stays.

Quality: ``ncc`` is the normalised cross-correlation of the two face images at the
optimum (over their overlap); ``second_peak_ratio`` is the best correlation of the
coarse angle search at least :data:`PEAK_SEPARATION_DEG` away from the best angle,
divided by the best one (1 = ambiguous). A match with ``ncc < WEAK_NCC`` or
``second_peak_ratio > AMBIGUOUS_RATIO`` is logged as a warning (check the placement).

Modules
-------
* :mod:`~grindstack.assemble.matrices`: manual and face-to-face placement matrices, moving meshes.
* :mod:`~grindstack.assemble.faces`: the face images of the first slices, resampling and warps.
* :mod:`~grindstack.assemble.ncc`: the coarse NCC search and the refinement of a candidate.
* :mod:`~grindstack.assemble.match`: :func:`match_faces` (the 2D face match) and the seam's figure.
* :mod:`~grindstack.assemble.auto`: the ``auto`` placement (face to face, seam-wall ICP).
* :mod:`~grindstack.assemble.join`: the halves' volumes joined on one grid.
* :mod:`~grindstack.assemble.seams`: the joined halves meshed once, caps and seam records.
* :mod:`~grindstack.assemble.assembly`: :func:`assemble_parts`, the entry.
"""

from grindstack.assemble.assembly import assemble_parts

__all__ = ["assemble_parts"]
