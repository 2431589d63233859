"""Where the project's outside data lives (``../shared/data`` beside the checkout, as
the team's machines have it; ``OMMATIDIA_DATA`` overrides), and skips for tests whose
data is not on this machine."""

import os
from pathlib import Path

import pytest


def data_root() -> Path | None:
    """The shared data folder, or None where this machine has none."""
    if "OMMATIDIA_DATA" in os.environ:
        candidates = [Path(os.environ["OMMATIDIA_DATA"])]
    else:
        # beside the checkout; a clone in a temporary folder (the pre-stop CI check) has
        # no ../shared, hence the team's fixed place
        candidates = [Path(__file__).resolve().parents[2] / "shared" / "data",
                      Path("/work/shared/data")]
    return next((root for root in candidates if root.is_dir()), None)


def shared(relative: str) -> Path:
    """The path of ``relative`` under the shared data; the test is skipped, saying what
    is missing, where this machine does not have it."""
    root = data_root()
    path = (root or Path("../shared/data")) / relative
    if root is None or not path.exists():
        pytest.skip(f"shared data {path} is not on this machine")
    return path
