"""The ``shared_data`` mark (see shared_data.py): a test's outside data is checked before
any of its fixtures run, so that a module fixture reading it fails or skips, under CI or
not, with the path it looked for rather than with its own error."""

from shared_data import shared


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "shared_data(*paths): the test reads these paths under the shared data "
                   "(a failure under CI where they are missing, else a skip)")


def pytest_runtest_setup(item):
    for mark in item.iter_markers("shared_data"):
        for relative in mark.args:
            shared(relative)
