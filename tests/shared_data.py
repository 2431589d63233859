"""Where the project's outside data lives (``../shared/data`` beside the checkout, as
the team's machines have it; ``OMMATIDIA_DATA`` overrides), and what a test whose data
is not on this machine does: under CI (``CI`` set, as CI services set it) it fails,
naming the path looked for, so that the README's real-data figures cannot turn into
silent skips; elsewhere (a clone in a temporary folder) it is skipped, saying what is
missing.  Point ``OMMATIDIA_DATA`` at the data to run them anywhere.

A test (or a module, through ``pytestmark``) that reads shared data says so with
``@pytest.mark.shared_data("relative/path", ...)``: conftest.py checks the paths before
any of the test's fixtures run."""

import os
from pathlib import Path

import pytest

from sim_bridge.data import data_root, where_data_is_looked_for


def under_ci() -> bool:
    """Whether this is a CI run: ``CI`` set to anything but empty, 0 or false."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def missing(what: str, remedy: str) -> None:
    """A test (or a test module, at import) cannot run because ``what`` is not on this
    machine: under CI a failure (a CI run that skipped it would pass without checking),
    elsewhere a skip."""
    message = f"{what} is not on this machine; {remedy}"
    if under_ci():
        pytest.fail(f"{message} (CI is set: a missing input fails the run)", pytrace=False)
    pytest.skip(message, allow_module_level=True)


def shared(relative: str) -> Path:
    """The path of ``relative`` under the shared data; :func:`missing` (a failure under
    CI, else a skip) naming the path looked for where this machine does not have it."""
    root = data_root()
    if root is None:
        missing(f"shared data {relative} (looked for {where_data_is_looked_for()})",
                "set OMMATIDIA_DATA=/path/to/data")
    path = root / relative
    if not path.exists():
        missing(f"shared data {path}", "set OMMATIDIA_DATA to a data folder that has it")
    return path


#: The built-in sequences that replay a recording from the shared data, and which.
RECORDED_BUILTINS = {"plaza-students01": "trajectories/students01/obsmat.txt"}


def builtin_site(name: str):
    """``load_site(name)``, first checking (:func:`shared`) the shared data a built-in
    that replays a recording needs (``plaza-students01`` and its variants)."""
    from sim_bridge.site import load_site
    for prefix, relative in RECORDED_BUILTINS.items():
        if name.startswith(prefix):
            shared(relative)
    return load_site(name)
