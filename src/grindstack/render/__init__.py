"""Turntable videos: Blender Cycles renders of meshes, turning like the virtual X-ray.

Two products share one rotation convention so that the same frame shows the specimen from
the same side:

* :func:`render_turntable` ray-traces one mesh or several parts (PLY/STL/OBJ in mm) with
  Blender Cycles (``bpy`` as a Python module, imported lazily) and writes an MP4, a poster
  PNG and the ``.blend`` scene.
* :func:`grindstack.xray.xray_video` projects the volume from the same sequence of angles.

The rotation convention and the framing (orthographic, on the bounding sphere, so the scale
bar is true everywhere in the picture) are :mod:`grindstack.framing`'s, shared with the X-ray.

Its modules:

* :mod:`grindstack.render.turntable`: the job, the Blender child process and its side of it;
* :mod:`grindstack.render.devices`: the Cycles device chosen, Blender's output silenced;
* :mod:`grindstack.render.scene_plan`: the pure scene steps (camera, lights, turn, settings as numbers);
* :mod:`grindstack.render.scene`: the Blender scene built from them;
* :mod:`grindstack.render.blend`: the ``.blend`` saved reproducibly;
* ``__main__``: the child process's entry (``python -m grindstack.render job.json``).
"""

from grindstack.render.turntable import render_turntable

__all__ = ["render_turntable"]
