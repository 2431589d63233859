"""`ommatidia up`: the whole street as separate processes on a local router.

Starts a Zenoh router on a free loopback port, the evaluator, one agent per camera and
the simulator, each as its own `ommatidia` process, waits for the evaluator's metrics,
and shuts everything down: also on Ctrl-C, and at once when any child dies (no orphans;
non-zero exit naming the child).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass

from sim_bridge.site import Site

from .mesh import say

STARTUP_S = 20.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, timeout: float) -> bool:
    give_up = time.monotonic() + timeout
    while time.monotonic() < give_up and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


@dataclass
class Child:
    name: str
    proc: subprocess.Popen


def ommatidia(*args: str) -> list[str]:
    """The command line of an `ommatidia` subcommand with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


def stop_all(children: list[Child], grace: float = 5.0) -> None:
    """SIGTERM every child still running (newest first), then SIGKILL the stragglers."""
    for child in reversed(children):
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
    give_up = time.monotonic() + grace
    for child in reversed(children):
        try:
            child.proc.wait(max(0.0, give_up - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.proc.kill()
            child.proc.wait()


def up(site: Site, scene: str, seed: int, frames: int | None, json_path: str | None,
       out_dir: str | None, deadline_ms: float, port: int | None = None) -> int:
    """Run everything; the evaluator's exit code, or the first failing child's."""
    port = port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "OMMATIDIA_CONNECT": endpoint, "OMMATIDIA_MODE": "client",
           "PYTHONUNBUFFERED": "1"}
    children: list[Child] = []

    def start(name: str, *args: str, quiet: bool = True) -> Child:
        out = subprocess.DEVNULL if quiet else None
        child = Child(name, subprocess.Popen(ommatidia(*args), env=env, stdout=out,
                                             stderr=subprocess.STDOUT if quiet else None))
        children.append(child)
        return child

    interrupted = False
    try:
        router = start("router", "router", "--listen", endpoint)
        if not wait_for_port(port, router.proc, STARTUP_S):
            say(f"up: the router did not come up on {endpoint}")
            return 1
        eval_args = ["evaluate", scene, "--idle-timeout", "60"]
        if json_path:
            eval_args += ["--json", json_path]
        if out_dir:
            eval_args += ["--out", out_dir]
        evaluator = start("evaluator", *eval_args, quiet=False)
        for cam in site.cameras:
            start(cam.id, "camera", scene, "--id", cam.id, "--deadline-ms", str(deadline_ms))
        sim_args = ["sim", scene, "--seed", str(seed)]
        if frames:
            sim_args += ["--frames", str(frames)]
        start("sim", *sim_args)
        say(f"up: router on {endpoint}, {len(site.cameras)} camera agents, sim, evaluator")
        while evaluator.proc.poll() is None:
            for child in children:
                code = child.proc.poll()
                # agents and the sim end by themselves (0) once the sequence is over
                if code is not None and child is not evaluator and (code != 0 or child is router):
                    say(f"up: {child.name} exited with code {code}; stopping everything")
                    return code or 1
            time.sleep(0.1)
        return evaluator.proc.returncode
    except KeyboardInterrupt:
        interrupted = True
        say("up: interrupted; stopping everything")
        return 130
    finally:
        stop_all(children)
        if interrupted:
            say("up: all processes stopped")
