"""Helpers shared by the tests: the repository root, the shared test data, the CLI runner and
the one-line error contract. Fixtures live in ``tests/conftest.py``; tests import these."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner, Result

ROOT = Path(__file__).resolve().parents[2]
SHARED_DATA = ROOT.parent / "shared" / "data"


def shared(*parts: str) -> Path:
    """A path under ../shared/data; the test skips (with the reason) when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared test data not found: {p}")
    return p


def run_cli(*args: object) -> Result:
    """Run ``ipmap ARGS`` in this process (exceptions propagate: a traceback fails the test)."""
    from cli.main import cli

    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def assert_clean_error(result: Result, *fragments: str) -> str:
    """Non-zero exit, exactly one line of output that starts with 'error:', no traceback."""
    text = (result.output or "").strip()
    assert result.exit_code != 0, text
    assert "Traceback" not in text, text
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, text
    assert lines[0].startswith("error:"), text
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    return lines[0]


def tiny_train_args(batch_size: int = 8, max_steps: int = 2) -> tuple[str, ...]:
    """``ipmap train`` options for a run of a few steps on a tiny network (seconds on a CPU)."""
    return (
        "--image-size", "32x48", "--encoder-width", "8", "--batch-size", str(batch_size),
        "--workers", "0", "--max-steps", str(max_steps), "--epochs", "1",
    )  # fmt: skip


__all__ = ["ROOT", "SHARED_DATA", "assert_clean_error", "run_cli", "shared", "tiny_train_args"]
