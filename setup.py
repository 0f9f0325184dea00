"""Build of grindstack's C extensions: ``grindstack._warp`` (the exact bilinear warp of
registration's pass 2, :func:`grindstack.register.warp.warp_slice`) and ``grindstack._slab``
(the volume slab's per-slice passes fused, :mod:`grindstack.imaging`); every other setting is in
pyproject.toml. The extensions are optional: without a C compiler the package installs,
registration uses Pillow and the volume numpy instead (the same bytes, slower)."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "grindstack._warp",
            sources=["src/grindstack/_warp.c"],
            optional=True,
            # the kernel must evaluate Pillow's double expressions exactly: no fused multiply-add
            extra_compile_args=["-O3", "-ffp-contract=off", "-fno-fast-math"],
        ),
        Extension(
            "grindstack._slab",
            sources=["src/grindstack/_slab.c"],
            optional=True,
            # the same float32 operations as the numpy path, in the same order: no fused forms,
            # no fast-math; -fno-trapping-math only lets the loops with selects vectorise (it
            # changes no value, only whether the FP exception flags may be raised speculatively)
            extra_compile_args=["-O3", "-ffp-contract=off", "-fno-fast-math", "-fno-trapping-math"],
        ),
    ]
)
