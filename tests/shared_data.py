"""Where the project's outside data lives (``../shared/data`` beside the checkout, as
the team's machines have it; ``OMMATIDIA_DATA`` overrides), and a skip for tests whose
data is not on this machine."""

import os
from pathlib import Path

import pytest


def _data_root() -> Path:
    if "OMMATIDIA_DATA" in os.environ:
        return Path(os.environ["OMMATIDIA_DATA"])
    beside = Path(__file__).resolve().parents[2] / "shared" / "data"
    # A clone in a temporary folder (the pre-stop CI check) has no ../shared.
    return beside if beside.is_dir() else Path("/work/shared/data")


DATA = _data_root()


def shared(relative: str) -> Path:
    """The path of ``relative`` under the shared data; the test is skipped, saying what
    is missing, where this machine does not have it."""
    path = DATA / relative
    if not path.exists():
        pytest.skip(f"shared data {path} is not on this machine")
    return path
