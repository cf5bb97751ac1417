"""ipmap's C kernels; everything else is in pyproject.toml.

Four plain C libraries: fusion (ipmap/fusion/_cfusion.c), terrain analysis and the exact
distance transforms (ipmap/maps/_cmaps.c), text maps (ipmap/formats/_ctext.c) and the rows of
16-bit depth PNGs (ipmap/formats/_cpng.c). They load with ctypes in a millisecond where
numba's import and cache loading take 0.3-0.5 s per process (docs/architecture.md). Each
extension is optional: without a C compiler the build goes on and ipmap runs the numba twins
instead, with the same results bit for bit (and OpenCV decodes every PNG). They need
no Python headers and are found and loaded with ctypes, never imported. A CFLAGS with
-ffast-math makes their build fail on purpose (see the sources), so numba runs then too.
Declared here rather than in pyproject.toml, whose ext-modules table setuptools still calls
experimental. -ffp-contract=off keeps the compiler from fusing multiplies and adds (FMA),
which would change the results' last bits.
"""

import sys

from setuptools import Extension, setup

args = [] if sys.platform == "win32" else ["-O3", "-ffp-contract=off"]
#: (module, source): the fusion, map (terrain, distance transform), text-map and PNG kernels
KERNELS = [
    ("ipmap.fusion._cfusion", "ipmap/fusion/_cfusion.c"),
    ("ipmap.maps._cmaps", "ipmap/maps/_cmaps.c"),
    ("ipmap.formats._ctext", "ipmap/formats/_ctext.c"),
    ("ipmap.formats._cpng", "ipmap/formats/_cpng.c"),
]
setup(
    ext_modules=[
        Extension(name, sources=[source], extra_compile_args=args, optional=True)
        for name, source in KERNELS
    ]
)
