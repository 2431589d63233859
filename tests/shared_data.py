"""Where the project's shared real data lives for the tests: ``../shared/data``
beside the repository (in a worktree, beside its root), else ``/work/shared/data``.
Tests that need it skip with a reason when neither is there."""

from pathlib import Path


def data_root() -> Path | None:
    """The shared data folder, or None."""
    for root in (Path(__file__).resolve().parents[1].parent / "shared" / "data",
                 Path("/work/shared/data")):
        if root.is_dir():
            return root
    return None
