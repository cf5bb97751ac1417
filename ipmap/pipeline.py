"""End-to-end steps shared by the CLI and the Python API."""

from __future__ import annotations

import json
import os
from pathlib import Path

from ipmap import __version__
from ipmap.config import FusionConfig, SourceConfig, to_dict
from ipmap.frames import Sequence
from ipmap.fusion import FusionResult, fuse, write_ply
from ipmap.sources import open_source


def fuse_source(source, output: Path | None, src_cfg: SourceConfig | None = None,
                fus_cfg: FusionConfig | None = None,
                progress_factory=None) -> tuple[FusionResult, Sequence]:
    """Open ``source``, fuse it and (if ``output``) write the PLY plus a ``.json`` sidecar
    recording the config and ipmap version."""
    src_cfg = src_cfg or SourceConfig()
    fus_cfg = fus_cfg or FusionConfig()
    fus_cfg.validate()
    seq = open_source(source, src_cfg)
    bar = progress_factory(len(seq), "fuse") if progress_factory else None
    try:
        result = fuse(seq, fus_cfg, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    if output is not None:
        output = Path(output)
        output.parent.mkdir(parents=True, exist_ok=True)
        write_ply(output, result.points)
        meta = {
            "ipmap_version": __version__,
            "source": seq.describe(),
            "source_config": to_dict(src_cfg),
            "fusion_config": to_dict(fus_cfg),
            "summary": result.summary(),
        }
        side = output.with_suffix(output.suffix + ".json")
        tmp = side.with_name(f".{side.name}.tmp{os.getpid()}")
        tmp.write_text(json.dumps(meta, indent=1))
        os.replace(tmp, side)
    return result, seq
