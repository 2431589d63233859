"""`ommatidia up`: the whole street as separate processes on a local router.

Starts a Zenoh router on a free loopback port, the evaluator, one agent per camera and
the simulator, each as its own `ommatidia` process, waits for the evaluator's metrics,
and shuts everything down: also on Ctrl-C, and at once when any child dies (no orphans;
non-zero exit naming the child).  With ``drones`` the simulator also serves the drones'
autopilots (ArduPilot style, on free loopback ports) and a drone agent per flying drone
flies its vehicle over MAVLink, tracks, classifies and chooses its viewpoints on the
mesh (:class:`Perception`: the policy, its weights, the belief rule); with the static
baseline every camera of it classifies.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from drone_agent.flight import SIGNING_KEY_SUFFIX
from drone_agent.viewpoints import DEFAULT_POLICY
from sim_bridge.site import Site, SiteError

from .mesh import LinkFaults, say

STARTUP_S = 20.0
RECORDER_FINISH_S = 60.0
MAX_RESTARTS = 5  # per child: an agent that keeps dying is a fault to stop on
LOG_TAIL_LINES = 20  # of a process that died, printed by `up`


@dataclass(frozen=True)
class Perception:
    """How the run classifies: the drones' ``policy`` and ``weights``, whether
    beliefs freeze at 0.95, or the ``static_baseline`` instead of drones."""

    policy: str = DEFAULT_POLICY
    weights: str | None = None
    freeze_beliefs: bool = False
    static_baseline: bool = False

    def drone_args(self) -> list[str]:
        return (["--policy", self.policy] + (["--weights", self.weights] if self.weights else [])
                + self.freeze_args())

    def freeze_args(self) -> list[str]:
        return ["--freeze-beliefs"] if self.freeze_beliefs else []

    def baseline_args(self) -> list[str]:
        return ["--static-baseline"] if self.static_baseline else []


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_block(count: int, step: int, tries: int = 50) -> int:
    """A base port with base + step * i free for i < count (ArduPilot SITL's layout)."""
    for _ in range(tries):
        base = free_port()
        ports = [base + step * i for i in range(count)]
        if ports[-1] < 65536 and all(_port_free(p) for p in ports):
            return base
    raise OSError(f"no {count} free ports {step} apart after {tries} tries")


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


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
    args: tuple[str, ...] = ()
    restarts: int = 0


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


class LocalMesh:
    """A router on a loopback port and the `ommatidia` processes started against it;
    used by `up` and by the mesh benchmark.  With ``tls`` (a certificate folder) and
    ``scene`` the router takes only mutual-TLS clients and enforces the scene's access
    control, and every process joins with its own certificate."""

    def __init__(self, port: int | None = None, tls: str | None = None,
                 scene: str | None = None, logs: Path | None = None):
        """``logs``: a folder where each process's output goes, ``<name>.log`` (a
        restarted process appends); None discards it."""
        self.logs = logs
        self.port = port or free_port()
        self.tls, self.scene = tls, scene
        self.endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{self.port}"
        self.env = {**os.environ, "OMMATIDIA_CONNECT": self.endpoint,
                    "OMMATIDIA_MODE": "client", "PYTHONUNBUFFERED": "1"}
        self.env.pop("OMMATIDIA_TLS", None)
        if tls:
            self.env["OMMATIDIA_TLS"] = tls
        self.children: list[Child] = []
        self.routers: list[Child] = []
        # where the simulator serves the drones' autopilots, and where drones dial them
        self.mavlink_bind = self.mavlink_address = "127.0.0.1"

    def start(self, name: str, *args: str, terminal: bool = False) -> Child:
        """Start ``ommatidia ARGS`` as ``name``; its output goes to the terminal with
        ``terminal``, else to its log (or nowhere)."""
        child = Child(name, self._spawn(name, args, terminal), args)
        self.children.append(child)
        return child

    def command(self, name: str, args) -> tuple[list[str], dict]:
        """The command line and environment of process ``name``."""
        return ommatidia(*args), self.env

    def _spawn(self, name: str, args, terminal: bool = False) -> subprocess.Popen:
        argv, env = self.command(name, args)
        if terminal:
            return subprocess.Popen(argv, env=env)
        with contextlib.ExitStack() as files:  # the child keeps its own descriptor
            out = (subprocess.DEVNULL if self.logs is None
                   else files.enter_context(open(self.log_of(name), "a")))
            return subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT)

    def joining(self, command: str) -> str:
        """How to run ``ommatidia COMMAND`` against this mesh from another terminal."""
        return (f"ommatidia {command} --connect {self.endpoint}"
                + (" --tls DIR" if self.tls else ""))

    def log_of(self, name: str) -> Path:
        return self.logs / f"{name}.log"

    def last_output(self, child: Child, lines: int = LOG_TAIL_LINES) -> list[str]:
        """The last lines a child wrote to its log (none without logs)."""
        if self.logs is None or not self.log_of(child.name).is_file():
            return []
        return self.log_of(child.name).read_text(errors="replace").splitlines()[-lines:]

    def restart(self, child: Child) -> None:
        """Start a dead child again with the arguments it had."""
        child.proc = self._spawn(child.name, child.args)
        child.restarts += 1

    def start_router(self) -> Child | None:
        """The router, once it accepts connections (None if it never does)."""
        secure = ["--tls", self.tls, "--site", self.scene] if self.tls else []
        router = self.start("router", "router", "--listen", self.endpoint, *secure)
        self.routers = [router]
        return router if wait_for_port(self.port, router.proc, STARTUP_S) else None

    def stop(self) -> None:
        stop_all(self.children)


class NamespacedMesh(LocalMesh):
    """The processes of `up --devices netns`: each device's in its own network namespace
    as a client of its own router, the routers linked to one another
    (:mod:`services.devices`)."""

    def __init__(self, network, logs: Path | None = None,
                 cuts: list[tuple[str, float, float]] = ()):
        """``cuts``: partitions, (device, seconds after the simulator starts, seconds
        cut off), for tests and benchmarks."""
        super().__init__(None, None, None, logs)
        self.network = network
        self.endpoint = next(iter(network.devices.values())).router
        self.mavlink_bind, self.mavlink_address = "0.0.0.0", network.devices["sim"].address
        self.cuts = list(cuts)
        self._timers: list[threading.Timer] = []

    def joining(self, command: str) -> str:
        """From the host, through the first device's namespace: the routers' addresses
        exist only inside the namespaces."""
        first = next(iter(self.network.devices.values()))
        return f"sudo ip netns exec {first.namespace} {super().joining(command)}"

    def start(self, name: str, *args: str, terminal: bool = False) -> Child:
        child = super().start(name, *args, terminal=terminal)
        if name == "sim":  # the run's clock starts with the simulator
            for device, at, seconds in self.cuts:
                for delay, act, what in ((at, self.network.cut, "cut off"),
                                         (at + seconds, self.network.heal, "back")):
                    timer = threading.Timer(delay, self._partition, (act, device, what))
                    timer.daemon = True
                    timer.start()
                    self._timers.append(timer)
        return child

    def _partition(self, act, device: str, what: str) -> None:
        try:
            act(device)
            say(f"up: {device} {what}")
        except Exception as err:  # the network is being removed: the run is over
            say(f"up: could not change {device}'s link: {err}")

    def stop(self) -> None:
        for timer in self._timers:
            timer.cancel()
        super().stop()

    def command(self, name: str, args) -> tuple[list[str], dict]:
        device = self.network.devices[name.removeprefix("router-")]
        return (self.network.command(device.name, ommatidia(*args)),
                {**self.env, "OMMATIDIA_CONNECT": device.router})

    def start_router(self) -> Child | None:
        """A router per device, each linked to the routers started before it; the first
        once every one accepts connections (None if one never does)."""
        for name, device in self.network.devices.items():
            config = self.logs / f"router-{name}.json"
            config.write_text(json.dumps({"connect": {
                "endpoints": self.network.routers_to_join(name)}}))
            self.routers.append(self.start(f"router-{name}", "router", "--listen",
                                           device.router, "--config", str(config)))
        for router, device in zip(self.routers, self.network.devices.values()):
            if not self.network.accepts(device.name, router.proc, STARTUP_S):
                return None
        return self.routers[0]


def up(site: Site, scene: str, seed: int, frames: int | None, json_path: str | None,
       out_dir: str | None, deadline_ms: float, port: int | None = None,
       drones: int = 0, perception: Perception = Perception(),
       faults: LinkFaults = LinkFaults(), record: str | None = None,
       restart: bool = False, tls: str | None = None, logs: str | None = None,
       realtime: bool = False, devices: str = "host", netem: str | None = None,
       cuts: list[tuple[str, float, float]] = ()) -> int:
    """Run everything; the evaluator's exit code, or the first failing child's.  With
    ``tls`` (a folder; "" for a temporary one) over mutual TLS and access control, with
    new certificates where the folder has none.  Every process but the evaluator (whose
    progress and table are the run's output) writes to ``<logs>/<name>.log``; without
    ``logs`` to a temporary folder, so that a process that dies still has its last
    lines printed.  ``realtime``: the simulator publishes at the site's frame rate
    whatever the agents do, each camera's frames stamped by its clock, and the cameras
    fuse what has arrived at each frame (docs/time.md).  ``devices`` "netns": every
    device in a network namespace of its own with its own router, ``netem`` the ``tc``
    discipline on each device's link (:mod:`services.devices`)."""
    if realtime and drones:
        raise SiteError("--realtime runs the static cameras: leave out --drones")
    if devices == "netns":
        from .devices import DeviceNetwork
        if tls is not None:
            raise SiteError("--devices netns runs the mesh over plain TCP: leave out --tls "
                            "(the certificates name 127.0.0.1, not the devices' addresses)")
        names = ["evaluator", "sim", *(c.id for c in site.cameras),
                 *(d.id for d in site.drones[:drones]), *(["recorder"] if record else [])]
        if unknown := [c for c, _, _ in cuts if c not in names]:
            raise SiteError(f"--cut {unknown[0]}: not a device of this run (devices: "
                            f"{', '.join(names)})")
        with log_folder(logs) as log_dir, DeviceNetwork(names, netem) as network:
            say(f"up: {len(names)} devices, each in network namespace {network.prefix}-<name>"
                f" on bridge {network.bridge}" + (f", links shaped `{netem}`" if netem else ""))
            return _up(site, scene, seed, frames, json_path, out_dir, deadline_ms,
                       NamespacedMesh(network, log_dir, cuts), drones, perception,
                       faults, record, restart, realtime)
    if netem is not None or cuts:
        raise SiteError("--netem and --cut act on the links of --devices netns: give that "
                        "too")
    with certificates(site, tls) as folder, log_folder(logs) as log_dir:
        return _up(site, scene, seed, frames, json_path, out_dir, deadline_ms,
                   LocalMesh(port, folder, scene, log_dir), drones, perception, faults,
                   record, restart, realtime)


@contextlib.contextmanager
def log_folder(logs: str | None):
    """``logs`` (created, kept, said where), or a temporary folder removed afterwards."""
    if logs is None:
        with tempfile.TemporaryDirectory(prefix="ommatidia-logs-") as folder:
            yield Path(folder)
        return
    path = Path(logs)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise SiteError(f"--logs {logs}: cannot make the folder: {err.strerror}") from None
    say(f"up: each process's output in {path}/<name>.log")
    yield path


@contextlib.contextmanager
def certificates(site: Site, tls: str | None):
    """The certificate folder to run with: None (plain TCP), a temporary folder of new
    certificates (``tls == ""``, removed afterwards), or ``tls`` itself, completed with
    its CA (a new one if it has none) when an identity of the site has no files there
    (or a drone no MAVLink signing key)."""
    from .certs import identities, make_certificates, missing
    if tls is None:
        yield None
    elif tls == "":
        with tempfile.TemporaryDirectory(prefix="ommatidia-certs-") as folder:
            make_certificates(site, folder, days=1)
            yield folder
    else:
        if missing(tls, identities(site), [d.id for d in site.drones]):
            make_certificates(site, tls)
        yield str(Path(tls).resolve())


def _up(site: Site, scene: str, seed: int, frames: int | None, json_path: str | None,
        out_dir: str | None, deadline_ms: float, mesh: LocalMesh, drones: int,
        perception: Perception, faults: LinkFaults, record: str | None,
        restart: bool, realtime: bool = False) -> int:
    interrupted = False
    try:
        router = mesh.start_router()
        if router is None:
            say(f"up: the router did not come up on {mesh.endpoint}")
            return 1
        eval_args = ["evaluate", scene, "--idle-timeout", "60", "--policy",
                     perception.policy, *perception.baseline_args()]
        if json_path:
            eval_args += ["--json", json_path]
        if out_dir:
            eval_args += ["--out", out_dir]
        evaluator = mesh.start("evaluator", *eval_args, terminal=True)
        timing = ["--realtime"] if realtime else []
        for cam in site.cameras:
            mesh.start(cam.id, "camera", scene, "--id", cam.id, "--deadline-ms", str(deadline_ms),
                       *perception.baseline_args(), *perception.freeze_args(), *faults.args(),
                       *timing)
        sim_args = ["sim", scene, "--seed", str(seed), *perception.baseline_args(), *timing]
        if frames:
            sim_args += ["--frames", str(frames)]
        awaited = [d.id for d in site.drones[:drones]]
        recorder = None
        if record:
            recorder = mesh.start("recorder", "record", scene, "--out", record, "--policy",
                       perception.policy, *perception.baseline_args())
            awaited.append("recorder")  # the first frame waits until it listens
        if awaited:
            sim_args += ["--wait-for", ",".join(awaited)]
        if drones:
            base = free_port_block(len(site.drones), 10)
            sim_args += ["--autopilot", "ardupilot", "--mavlink-base-port", str(base),
                         "--mavlink-host", mesh.mavlink_bind]
            # over TLS the MAVLink links are signed too, with the certificates' drone keys
            if mesh.tls:
                sim_args += ["--mavlink-signing", mesh.tls]
            for i, drone in enumerate(site.drones[:drones]):
                signed = (["--mavlink-key",
                           str(Path(mesh.tls) / f"{drone.id}{SIGNING_KEY_SUFFIX}")]
                          if mesh.tls else [])
                mesh.start(drone.id, "drone", scene, "--id", drone.id, "--mavlink",
                           f"tcp:{mesh.mavlink_address}:{base + 10 * i}", "--deadline-ms",
                           str(deadline_ms),
                           *perception.drone_args(), *faults.args(), *signed)
        else:
            sim_args += ["--no-drones"]
        mesh.start("sim", *sim_args)
        say(f"up: router on {mesh.endpoint}{' (mutual TLS)' if mesh.tls else ''} "
            f"(`{mesh.joining('status')}`), {len(site.cameras)} camera agents, "
            f"{drones} drone agents, sim, evaluator")
        say(f"up: to watch it in 3-D: `{mesh.joining(f'view {scene}')}`")
        # what --restart brings back: the router and the agents, whose state the others
        # hold too (a camera recovers its people from its neighbours' trackers, sec. 4.3);
        # not the sim, evaluator or recorder, whose runs would start again from nothing
        restartable = {*(r.name for r in mesh.routers), *(c.id for c in site.cameras),
                       *(d.id for d in site.drones[:drones])}
        while evaluator.proc.poll() is None:
            for child in mesh.children:
                code = child.proc.poll()
                # agents and the sim end by themselves (0) once the sequence is over
                if code is None or child is evaluator or (code == 0
                                                          and child not in mesh.routers):
                    continue
                if restart and child.name in restartable and child.restarts < MAX_RESTARTS:
                    say(f"up: {child.name} exited with code {code}; restarting it "
                        f"({child.restarts + 1} of at most {MAX_RESTARTS})")
                    mesh.restart(child)
                    continue
                say(f"up: {child.name} exited with code {code}; stopping everything")
                tail = mesh.last_output(child)
                if tail:
                    say(f"up: the last lines of {mesh.log_of(child.name)}:\n"
                        + "\n".join(f"  {line}" for line in tail))
                return code or 1
            time.sleep(0.1)
        if recorder is not None:
            # it scores its log and appends the metrics once the sequence has ended
            try:
                recorder.proc.wait(RECORDER_FINISH_S)
            except subprocess.TimeoutExpired:
                say(f"up: the recorder did not finish within {RECORDER_FINISH_S:.0f} s")
        return evaluator.proc.returncode
    except KeyboardInterrupt:
        interrupted = True
        say("up: interrupted; stopping everything")
        return 130
    finally:
        mesh.stop()
        if interrupted:
            say("up: all processes stopped")
