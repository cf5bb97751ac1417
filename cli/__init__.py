"""ipmap's command line: a thin click layer over the library's config objects."""

import os
import sys

# numpy asks the kernel for transparent huge pages for every array of 4 MB or more. A short
# process that fills fresh arrays once pays for them: on the 2-core VMs measured, a map build's
# first 3-D ESDF took 1.4-2.3 s instead of 0.44 s and noisy fusion 5.2 s instead of 4.4 s, and
# no command got faster with them. Set before numpy is imported (it reads the variable then);
# an explicit NUMPY_MADVISE_HUGEPAGE in the environment wins. The library leaves it alone.
os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
try:  # numpy's import would fail on anything else, with a traceback
    int(os.environ["NUMPY_MADVISE_HUGEPAGE"])
except ValueError:
    sys.stderr.write(
        f"error: NUMPY_MADVISE_HUGEPAGE={os.environ['NUMPY_MADVISE_HUGEPAGE']!r}: use 0 or 1\n"
    )
    raise SystemExit(2) from None
