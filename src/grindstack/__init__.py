"""grindstack: serial-grinding photographs to registered stacks, volumes, meshes and renders.

The algorithms live in one module per stage (``simulate``, ``register``, ``volume``,
``retouch``, ``mesh``, ``assemble``, ``render``); ``io`` does slice discovery and image
I/O, ``geometry`` the rigid-transform convention shared by all stages.
"""

__version__ = "0.1.0"
