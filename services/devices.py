"""`ommatidia up --devices netns`: every device in a Linux network namespace of its own.

Separate processes on one host share one loopback, so no message of an `up` run ever
crosses a network interface or more than one router.  Here each device (every camera
agent, every drone agent, the simulator, the evaluator, the recorder) gets a network
namespace with one interface (``eth0``, a veth pair) on a bridge that this module
creates and removes, an address of its own on a private /24 (only inside the
namespaces: the host gets none, so nothing on it changes), and a Zenoh router of its
own that its processes are clients of; the routers link to one another, so every
message between two devices leaves one namespace's interface, crosses the bridge and
passes two routers.  The drones' MAVLink links cross too: the simulator serves the
autopilots on its address and each drone agent connects to it from its own namespace.

``shaping``: a ``tc`` queueing discipline put on every device's interface (``netem
delay 50ms 10ms loss 1%``, or ``tbf rate 1mbit burst 32kbit latency 400ms``); a string
``tc`` refuses is one clear error, with everything created removed.  The kernel must
have the discipline (``sch_netem`` for netem).

Nothing is left behind: everything is named with a prefix unique to the run
(``om`` and four hex digits), removed when the run ends or is interrupted, and, should
the run itself be killed, by a watchdog process that removes whatever has the prefix
once its pipe from the run closes.  Needs root (``CAP_NET_ADMIN``) and ``ip`` / ``tc``
(iproute2).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

SUBNET_FIRST_OCTETS = "10.213"
"""Devices' addresses are ``10.213.K.2`` and up, K drawn per run (only inside the
namespaces, on a bridge with no host address)."""
ROUTER_PORT = 7447
IP_TIMEOUT_S = 10.0
STOP_GRACE_S = 2.0  # what is still running in a namespace being removed: SIGTERM, then this, SIGKILL


class DeviceError(RuntimeError):
    """A device network that cannot be made; the message says what and why."""


@dataclass(frozen=True)
class Device:
    name: str
    namespace: str
    address: str
    veth: str  # the host end of its link, on the bridge

    @property
    def router(self) -> str:
        """The Zenoh endpoint of the device's own router."""
        return f"tcp/{self.address}:{ROUTER_PORT}"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    if check and done.returncode != 0:
        raise DeviceError(f"`ip {' '.join(args)}` failed: {done.stderr.strip()}")
    return done


def left_behind(prefix: str) -> list[str]:
    """The namespaces and links whose names start with ``prefix`` (what a run leaves)."""
    spaces = _ip("netns", "list", check=False).stdout.split()
    links = [line.split(":")[1].strip().split("@")[0]
             for line in _ip("-o", "link", "show", check=False).stdout.splitlines()
             if ":" in line]
    return [n for n in spaces + links if n.startswith(prefix)]


def remove_all(prefix: str) -> None:
    """Stop whatever still runs in the namespaces whose names start with ``prefix``,
    remove them (their veth ends and queueing disciplines go with them) and the links
    with the prefix; what is already gone is fine."""
    spaces = [n for n in _ip("netns", "list", check=False).stdout.split()
              if n.startswith(prefix)]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        pids = [int(p) for n in spaces
                for p in _ip("netns", "pids", n, check=False).stdout.split()]
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        if pids and sig == signal.SIGTERM:
            time.sleep(STOP_GRACE_S)
    for name in spaces:
        _ip("netns", "delete", name, check=False)
    for name in left_behind(prefix):
        _ip("link", "delete", name, check=False)


def unavailable() -> str | None:
    """Why this machine cannot make device networks (None if it can): Linux, root,
    iproute2, and the kernel letting us make a namespace (a container without
    CAP_NET_ADMIN does not)."""
    if not sys.platform.startswith("linux"):
        return "Linux network namespaces only"
    if os.geteuid() != 0:
        return "needs root (it creates network namespaces and a bridge): run it with sudo"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip`"
    probe = f"omprobe{os.getpid()}"
    made = _ip("netns", "add", probe, check=False)
    _ip("netns", "delete", probe, check=False)
    if made.returncode != 0:
        return f"cannot make a network namespace here: {made.stderr.strip()}"
    return None


class DeviceNetwork:
    """The namespaces, bridge and addresses of ``names`` (see the module docstring);
    a context manager that removes them all at its end."""

    def __init__(self, names: list[str], shaping: str | None = None):
        why = unavailable()
        if why is None and shaping and shutil.which("tc") is None:
            why = "needs iproute2's `tc` to shape the links"
        if why is not None:
            raise DeviceError(f"--devices netns: {why}")
        self.prefix = f"om{secrets.token_hex(2)}"
        while left_behind(self.prefix):  # another run's (or a killed one's) names
            self.prefix = f"om{secrets.token_hex(2)}"
        self.bridge = f"{self.prefix}br"
        subnet = f"{SUBNET_FIRST_OCTETS}.{secrets.randbelow(250) + 1}"
        self.devices = {n: Device(n, f"{self.prefix}-{n}", f"{subnet}.{i + 2}",
                                  f"{self.prefix}v{i}") for i, n in enumerate(names)}
        if len(self.devices) > 250:
            raise DeviceError(f"--devices netns: {len(names)} devices, at most 250")
        self.shaping = shaping
        self._watchdog: subprocess.Popen | None = None

    def __enter__(self) -> "DeviceNetwork":
        # first the watchdog: whatever happens to this process from here, it cleans up
        self._watchdog = subprocess.Popen(
            [sys.executable, "-m", "services.devices", "--remove-on-eof", self.prefix],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            self._create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _create(self) -> None:
        _ip("link", "add", self.bridge, "type", "bridge")
        _ip("link", "set", self.bridge, "up")
        for d in self.devices.values():
            _ip("netns", "add", d.namespace)
            _ip("link", "add", d.veth, "type", "veth", "peer", "name", "eth0", "netns",
                d.namespace)
            _ip("link", "set", d.veth, "master", self.bridge)
            _ip("link", "set", d.veth, "up")
            _ip("-n", d.namespace, "addr", "add", f"{d.address}/24", "dev", "eth0")
            _ip("-n", d.namespace, "link", "set", "eth0", "up")
            _ip("-n", d.namespace, "link", "set", "lo", "up")
            if self.shaping:
                done = _ip("netns", "exec", d.namespace, "tc", "qdisc", "add", "dev", "eth0",
                           "root", *self.shaping.split(), check=False)
                if done.returncode != 0:
                    raise DeviceError(f"--netem {self.shaping!r}: tc refused it "
                                      f"({done.stderr.strip() or done.returncode}); nothing "
                                      "was left behind")

    def close(self) -> None:
        remove_all(self.prefix)
        if self._watchdog is not None:
            self._watchdog.stdin.close()  # it finds nothing left, and exits
            self._watchdog.wait(IP_TIMEOUT_S)
            self._watchdog = None

    # -- what runs in it ---------------------------------------------------------------
    def command(self, name: str, argv: list[str]) -> list[str]:
        """``argv`` run inside device ``name``'s namespace."""
        return ["ip", "netns", "exec", self.devices[name].namespace, *argv]

    def routers_to_join(self, name: str) -> list[str]:
        """The routers device ``name``'s router connects to: every one before it (so
        that each pair is linked once)."""
        order = list(self.devices)
        return [self.devices[n].router for n in order[:order.index(name)]]

    def accepts(self, name: str, proc: subprocess.Popen, timeout_s: float) -> bool:
        """Whether device ``name``'s router accepts connections within ``timeout_s``
        (asked from inside its namespace, the only place its address is)."""
        d = self.devices[name]
        probe = ("import socket, sys, time\n"
                 f"give_up = time.monotonic() + {timeout_s}\n"
                 "while time.monotonic() < give_up:\n"
                 "    with socket.socket() as s:\n"
                 f"        if s.connect_ex(({d.address!r}, {ROUTER_PORT})) == 0:\n"
                 "            sys.exit(0)\n"
                 "    time.sleep(0.05)\n"
                 "sys.exit(1)\n")
        done = subprocess.run(self.command(name, [sys.executable, "-c", probe]),
                              timeout=timeout_s + IP_TIMEOUT_S)
        return done.returncode == 0 and proc.poll() is None

    def cut(self, name: str) -> None:
        """Take device ``name`` off the network (its interface down): a partition."""
        _ip("-n", self.devices[name].namespace, "link", "set", "eth0", "down")

    def heal(self, name: str) -> None:
        _ip("-n", self.devices[name].namespace, "link", "set", "eth0", "up")


def _watch(prefix: str) -> None:
    """The watchdog: block until the pipe from the run closes, then remove its names."""
    try:
        sys.stdin.buffer.read()
    finally:
        remove_all(prefix)


if __name__ == "__main__" and sys.argv[1:2] == ["--remove-on-eof"]:
    _watch(sys.argv[2])
