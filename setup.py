"""Build of grindstack's one C extension, ``grindstack._warp`` (the exact bilinear warp of
registration's pass 2, :func:`grindstack.register.warp.warp_slice`); every other setting is in
pyproject.toml. The extension is optional: without a C compiler the package installs and
registration uses Pillow instead (the same bytes, slower)."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "grindstack._warp",
            sources=["src/grindstack/_warp.c"],
            optional=True,
            # the kernel must evaluate Pillow's double expressions exactly: no fused multiply-add
            extra_compile_args=["-O3", "-ffp-contract=off", "-fno-fast-math"],
        )
    ]
)
