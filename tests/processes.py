"""`ommatidia` processes for the end-to-end tests: start one, stop several cleanly."""

import os
import signal
import subprocess
import sys


def ommatidia(*args, env=None, **kw):
    """`ommatidia ARGS` as a child process with pipes for its output."""
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args],
                            env={**os.environ, **(env or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def stop(*procs):
    """SIGTERM each process still running, then kill whichever does not end in 10 s."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
