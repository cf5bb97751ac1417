"""A source fused into a cloud file: ``cloud.ply`` with a ``.json`` sidecar recording the
source, the config and the ipmap version.

What ``ipmap fuse`` runs. Kept apart from :mod:`ipmap.pipeline`, which imports the mapping
stages too (scipy, h5py: 0.25 s more start-up that a fusion never uses).
"""

from __future__ import annotations

import json
from pathlib import Path

from ipmap import __version__
from ipmap.cache import file_sha256
from ipmap.config import FusionConfig, SourceConfig, to_dict
from ipmap.formats.iplanner_text import write_text_atomic
from ipmap.formats.ply import write_ply
from ipmap.frames import Sequence
from ipmap.fusion.voxels import FusionResult, fuse
from ipmap.sources import open_source


def fuse_source(
    source,
    output: Path | None,
    src_cfg: SourceConfig | None = None,
    fus_cfg: FusionConfig | None = None,
    progress_factory=None,
    seq: Sequence | None = None,
) -> tuple[FusionResult, Sequence]:
    """Open ``source`` (unless already opened as ``seq``), fuse it and (if ``output``) write
    the PLY plus a ``.json`` sidecar recording the config and ipmap version."""
    src_cfg = src_cfg or SourceConfig()
    fus_cfg = fus_cfg or FusionConfig()
    fus_cfg.validate()
    seq = seq if seq is not None else open_source(source, src_cfg)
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
        side = output.with_suffix(output.suffix + ".json")
        write_text_atomic(side, json.dumps(cloud_record(result, seq, src_cfg, fus_cfg), indent=1))
    return result, seq


def cloud_record(
    result: FusionResult, seq: Sequence, src_cfg: SourceConfig, fus_cfg: FusionConfig
) -> dict:
    """What a fused cloud's ``.json`` sidecar records: config, source, ipmap version."""
    return {
        "ipmap_version": __version__,
        "source": seq.describe(),
        "source_config": to_dict(src_cfg),
        "fusion_config": to_dict(fus_cfg),
        "summary": result.summary(),
    }


def write_cloud(
    cloud_path: Path,
    result: FusionResult,
    seq: Sequence,
    src_cfg: SourceConfig,
    fus_cfg: FusionConfig,
    fingerprint: str,
) -> None:
    """A map folder's ``cloud.ply`` and its sidecar, which ties it to its source and config
    (the fingerprint) and to its own bytes (size, checksum)."""
    write_ply(cloud_path, result.points)
    meta = cloud_record(result, seq, src_cfg, fus_cfg)
    meta["fingerprint"] = fingerprint
    meta.update(cloud_stamp(cloud_path))
    write_text_atomic(cloud_path.with_suffix(".ply.json"), json.dumps(meta, indent=1))


def cloud_stamp(path: Path) -> dict:
    """What ties a sidecar to its cloud: the cloud file's size and SHA-256."""
    return {"cloud_bytes": path.stat().st_size, "cloud_sha256": file_sha256(path)}
