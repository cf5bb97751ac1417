"""The C fusion kernels (ipmap/fusion/_cfusion.c); everything else is in pyproject.toml.

They load with ctypes in a millisecond where numba's import and first call take 0.3-0.5 s
(docs/architecture.md). The extension is optional: without a C compiler the build goes on and
ipmap runs the numba kernels instead, with the same results bit for bit. It is a plain C
library (no Python headers needed), found and loaded with ctypes, never imported. A CFLAGS
with -ffast-math makes its build fail on purpose (see the source), so numba runs then too.
Declared here rather than in pyproject.toml, whose ext-modules table setuptools still calls
experimental. -ffp-contract=off keeps the compiler from fusing multiplies and adds (FMA),
which would change the sums' last bits.
"""

import sys

from setuptools import Extension, setup

args = [] if sys.platform == "win32" else ["-O3", "-ffp-contract=off"]
setup(
    ext_modules=[
        Extension(
            "ipmap.fusion._cfusion",
            sources=["ipmap/fusion/_cfusion.c"],
            extra_compile_args=args,
            optional=True,
        )
    ]
)
