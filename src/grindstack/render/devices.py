"""Cycles devices: the requested device chosen from what Blender finds, and Blender's C-level
output silenced while it renders.
"""

from __future__ import annotations

import contextlib
import os

from grindstack.io import InputError

GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")


def select_device(requested: str, available: dict[str, list[str]]) -> tuple[str, str | None]:
    """Choose the Cycles device.

    Parameters
    ----------
    requested : str
        ``"auto"`` (a GPU if there is one, else the CPU), ``"cpu"``, ``"gpu"`` (a GPU or an
        error) or a backend name (``"optix"``, ``"cuda"``, ``"hip"``, ``"oneapi"``,
        ``"metal"``: that backend or an error).
    available : dict
        Backend name -> names of the GPU devices it found (empty list: none).

    Returns
    -------
    (device, backend) : ("CPU", None) or ("GPU", backend), backends preferred in the order
    OPTIX, CUDA, HIP, ONEAPI, METAL.
    """
    req = str(requested).strip().lower()
    found = [b for b in GPU_BACKENDS if available.get(b)]
    if req == "cpu":
        return "CPU", None
    if req in ("auto", "gpu"):
        if found:
            return "GPU", found[0]
        if req == "auto":
            return "CPU", None
        raise InputError(
            f"render.device is 'gpu' but Cycles found no GPU (checked {', '.join(GPU_BACKENDS)}); "
            "set render.device: auto (uses the CPU when there is no GPU) or cpu"
        )
    if req.upper() in GPU_BACKENDS:
        if available.get(req.upper()):
            return "GPU", req.upper()
        raise InputError(
            f"render.device is {requested!r} but Cycles found no {req.upper()} device "
            f"(found: {', '.join(found) or 'no GPU'}); set render.device: auto, gpu or cpu"
        )
    raise InputError(f"render.device must be auto, cpu, gpu or a backend name, not {requested!r}")


def _available_gpus() -> dict[str, list[str]]:
    import bpy

    prefs = bpy.context.preferences.addons["cycles"].preferences
    out: dict[str, list[str]] = {}
    for backend in GPU_BACKENDS:
        try:
            prefs.compute_device_type = backend
        except (TypeError, ValueError):
            continue
        try:
            prefs.refresh_devices()
        except Exception:  # noqa: BLE001 - a broken driver must not stop CPU rendering
            continue
        out[backend] = [d.name for d in prefs.devices if d.type == backend]
    return out


def _configure_device(scene, requested: str, log) -> tuple[str, str | None]:
    import bpy

    with _quiet():
        available = _available_gpus() if str(requested).lower() != "cpu" else {}
    device, backend = select_device(requested, available)
    prefs = bpy.context.preferences.addons["cycles"].preferences
    if device == "GPU":
        prefs.compute_device_type = backend
        prefs.refresh_devices()
        for d in prefs.devices:
            d.use = d.type == backend
        names = [d.name for d in prefs.devices if d.use]
        log.info("Cycles device: GPU %s (%s)", backend, ", ".join(names))
    else:
        log.info("Cycles device: CPU")
    scene.cycles.device = device
    return device, backend


@contextlib.contextmanager
def _quiet():
    """Silence Blender's C-level stdout chatter (render progress lines)."""
    try:
        fd = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)
