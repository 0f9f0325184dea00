"""Virtual X-ray videos: the volume seen through, as on a radiograph, turning like the
turntable (same frames, angles, framing and size; :mod:`grindstack.framing`).

:class:`~grindstack.xray.projector.XrayProjector` resamples one volume, or several placed
volumes (an assembly), onto a near-isotropic grid and projects it orthographically by
shear-warp; :func:`xray_video` and :func:`xray_assembly_video` write the MP4 and a poster, their display
from one settings object (:class:`grindstack.params.XrayParams`; :func:`xray_settings` the defaults).
Modes: ``fossil`` (the volume prepared like the mesh: matrix black, the fossil's thickness as
brightness), ``mean`` and ``max`` (of the whole grey volume). numpy/scipy only.

Its modules:

* :mod:`grindstack.xray.videos`: the volume read, the parts placed, the MP4 and poster written;
* :mod:`grindstack.xray.parts`: the modes, the fossil ramp, one placed volume and its region;
* :mod:`grindstack.xray.projector`: the shear-warp projector;
* :mod:`grindstack.xray.frames`: contrast, display and the frames of a turn.

Layer: outputs.
"""

from grindstack.xray.videos import xray_assembly_video, xray_settings, xray_video

__all__ = ["xray_assembly_video", "xray_settings", "xray_video"]
