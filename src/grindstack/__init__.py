"""grindstack: serial-grinding photographs to registered stacks, volumes, meshes and renders.

The algorithms live in one module per stage (``simulate``, ``register``, ``volume``,
``retouch``, ``mesh``, ``assemble``, ``render``); ``io`` does slice discovery and image
I/O, ``geometry`` the rigid-transform convention shared by all stages.

:func:`lazy_api` lets a stage package load the module of each name of its API on first use
(PEP 562): a job imports only what it takes (the threshold's job not the volume slab's
retouching and segmentation).
"""

import importlib

__version__ = "0.1.0"


def lazy_api(package: str, homes: dict[str, str]):
    """The module ``__getattr__`` and ``__dir__`` of a stage package whose API is loaded lazily.

    Parameters
    ----------
    package : str
        The package's ``__name__`` (``grindstack.volume``).
    homes : dict
        ``{name of the API: the package's module that defines it}`` (``{"choose_threshold":
        "threshold"}``); ``from grindstack.volume import choose_threshold`` then imports
        ``grindstack.volume.threshold`` alone, once, and the name is kept in the package.
    """
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str):
        if name not in homes:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{homes[name]}"), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(homes))

    return __getattr__, __dir__
