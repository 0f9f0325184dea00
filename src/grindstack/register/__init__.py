"""Registration and cropping of a slice stack.

Every photo of a grinding run is aligned to a datum photo before anything else.

* **Fiducial method** (default): the sawn block's two polished perpendicular faces show in
  every photo as two straight sharp edges (light matrix against dark resin) meeting at a
  corner. Each edge is located to sub-pixel precision on every row/column (peak of the
  smoothed gradient profile, log-parabola interpolation), a line is fitted robustly
  (RANSAC on the coarse block outline, then iterative inlier least squares at full
  resolution) and the rigid transform that puts the corner and the edge angles where they
  are on the datum photo is computed.
* **Intensity method** (stacks without edges, and the fallback for photos whose edges are
  not found): rigid registration by phase correlation with an angle search, refined by a
  robust Gauss-Newton (Lucas-Kanade) fit, chained along the stack with drift control
  (every ``KEYFRAME_EVERY`` slices a direct registration to the datum corrects the chain).
* **Manual corrections** (TSV) are composed after the automatic transform.
* **Crop**: one box for all slices, in datum-photo pixels ``[x0, y0, x1, y1)``.

Transforms follow :mod:`grindstack.geometry`: ``G_i`` maps photo ``i`` onto the datum
photo, about the image centre.

:func:`register_specimen` runs these steps in order: :func:`check_register_params`, the
method (``auto``: :func:`choose_method`), pass 1 (the fiducial fits with the intensity
fallback, or the intensity chain with :func:`keyframes` and :func:`spread_drift_correction`),
:func:`apply_corrections`, the crop (explicit, or automatic and
:func:`shrink_crop_to_photos`), the table (:func:`write_transforms_tsv`) and plots, pass 2
(warp and write, :func:`stack_continuity`), and the gates (:func:`registration_checks`).

The package's modules, bottom to top: ``helpers`` (BLAS limit, block mean, coarse block
mask), ``fiducial`` and ``intensity`` (the two methods), ``warp`` (the warp kernel),
``crop``, ``method`` (``auto``), ``checks`` (the QC), ``stack`` (the phases' shared state and
documents), ``reports`` (table and plots), and the phases: ``pass1`` (1: the datum, 2: pass 1
by slab), ``plan`` (3), ``pass2`` (4: pass 2 by slab, 5: checks and records) and ``specimen``
(all five in one process: the workflow's one job for a stack that fits one slab). The API
below is what the workflow's rule scripts use, each name loaded from its module on first use
(:func:`grindstack.lazy_api`).
"""

from typing import TYPE_CHECKING

from grindstack import lazy_api

if TYPE_CHECKING:  # the API's names for readers and checkers; each is loaded on first use (below)
    from grindstack.register.pass1 import register_datum, register_fit
    from grindstack.register.pass2 import register_finish, register_warp
    from grindstack.register.plan import register_plan
    from grindstack.register.specimen import register_specimen
    from grindstack.register.stack import save_fit, save_warp

__all__ = ["register_datum", "register_fit", "register_plan", "register_warp", "register_finish", "save_fit",
           "save_warp", "register_specimen"]

#: a job imports only the module of the phase it runs (the fit's job not the plan's and the warp's)
__getattr__, __dir__ = lazy_api(__name__, {
    "register_datum": "pass1", "register_fit": "pass1", "register_finish": "pass2", "register_warp": "pass2",
    "register_plan": "plan", "register_specimen": "specimen", "save_fit": "stack", "save_warp": "stack"})
