"""Open3D, imported once and quietly (its warnings go to stdout and would break the CLI's
one-line error contract; ipmap reports problems itself)."""

from __future__ import annotations


def o3d():
    import open3d

    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d
