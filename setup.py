"""Build the small-batch C core (``dhlearn._fastkin``); all other metadata is in pyproject.toml.

The extension is optional: where it cannot be compiled, dhlearn installs anyway and
``dhlearn.kinematics.fast`` falls back to the torch kernels (slower at batch 1, same results).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "dhlearn._fastkin",
            sources=["csrc/fastkin.c"],
            extra_compile_args=["-O2", "-std=c99", "-fno-math-errno"],
            optional=True,
        )
    ]
)
