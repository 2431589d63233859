"""Zenoh sessions for every process of the mesh: settings, opening, the router.

Where a process connects comes from, in this order: command-line flags, the
environment (``OMMATIDIA_CONNECT``, ``OMMATIDIA_LISTEN`` — comma-separated endpoints —
and ``OMMATIDIA_MODE``), the site file's ``[mesh]`` table, and the default (a client of
a router on ``tcp/127.0.0.1:7447``).  Scouting is always off: the defaults would listen
on every interface and multicast, which a camera network on a shared LAN must not do.

With a certificate folder (``--tls DIR``, ``OMMATIDIA_TLS``, the site's ``mesh.tls``;
made by `ommatidia certs`) a process joins over mutual TLS as the identity its role
gives it (its agent id, or ``sim``, ``evaluator``, ...), and only as a client: the
router's access control (:mod:`services.access`) is what keeps each agent to its own
keys, and peers talking to each other directly would go round it.
"""

from __future__ import annotations

import bisect
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("client", "peer")


class MeshError(RuntimeError):
    """A process could not join the mesh; the message says where and why."""


@dataclass(frozen=True)
class MeshSettings:
    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    #: folder of the site's certificates: join over mutual TLS as ``identity``
    tls: str | None = None
    identity: str | None = None

    def __post_init__(self) -> None:
        if self.tls is None:
            return
        if self.mode != "client":
            raise MeshError("--tls: join as a client of the router (peers would bypass its "
                            "access control)")
        plain = [e for e in self.connect if not e.startswith("tls/")]
        if plain or not self.connect:
            raise MeshError(f"--tls: connect to tls/ endpoints, got "
                            f"{', '.join(plain) or 'none'}")
        if self.identity is None:
            raise MeshError("--tls: this process has no identity to join as")
        from .certs import check_folder
        check_folder(self.tls, self.identity)

    def zenoh_config(self) -> dict:
        """The JSON5 configuration of a session with these settings."""
        config: dict = {"mode": self.mode,
                        # reconnect within about a second after a router restart
                        "connect": {"endpoints": list(self.connect),
                                    "retry": {"period_init_ms": 100, "period_max_ms": 500}},
                        "scouting": {"multicast": {"enabled": False},
                                     "gossip": {"enabled": False}}}
        if self.listen:
            config["listen"] = {"endpoints": list(self.listen)}
        if self.tls is not None:
            config["transport"] = tls_transport(self.tls, self.identity, listen=False)
        return config


def tls_transport(folder: str, identity: str, listen: bool) -> dict:
    """Zenoh's ``transport`` section for mutual TLS as ``identity``: its certificate
    and key, and the site CA that the other side's certificate must be signed by."""
    from .certs import ca_certificate, files_of
    files = files_of(folder, identity)
    side = "listen" if listen else "connect"
    return {"link": {"tls": {"root_ca_certificate": str(ca_certificate(folder)),
                             "enable_mtls": True,
                             f"{side}_certificate": str(files.certificate),
                             f"{side}_private_key": str(files.private_key)}}}


@dataclass(frozen=True)
class LinkFaults:
    """Injected transport faults on what an agent sends its neighbours (tracker and
    belief messages), for tests and benchmarks: each message is lost with probability
    ``loss``, and the rest arrive ``delay_ms`` late, give or take a normal jitter of std
    ``jitter_ms`` (never early; a message may then overtake an earlier one, as on a
    network with jitter).  The evaluation channel (estimates) and the camera's own
    sensor frames are spared: faults are between agents, and the scores must still see
    every frame.  Losses and jitter are drawn from the sender's id, so a run repeats."""

    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss <= 1.0:
            raise MeshError(f"--loss must be in [0, 1], got {self.loss}")
        for flag, value in (("--delay-ms", self.delay_ms), ("--jitter-ms", self.jitter_ms)):
            if not 0.0 <= value <= 60_000:
                raise MeshError(f"{flag} must be in [0, 60000], got {value}")

    def __bool__(self) -> bool:
        return self.loss > 0 or self.delay_ms > 0 or self.jitter_ms > 0

    def args(self) -> list[str]:
        """The agent flags that set these faults."""
        if not self:
            return []
        return ["--loss", str(self.loss), "--delay-ms", str(self.delay_ms)] + (
            ["--jitter-ms", str(self.jitter_ms)] if self.jitter_ms else [])

    def delay_s(self, rng) -> float:
        """One message's delay."""
        jitter = self.jitter_ms * rng.standard_normal() if self.jitter_ms else 0.0
        return max(0.0, self.delay_ms + jitter) / 1e3

    def wrap(self, publisher, sender: str) -> "FaultyPublisher":
        return FaultyPublisher(publisher, self, sender)


class FaultyPublisher:
    """A Zenoh publisher behind :class:`LinkFaults`: ``put`` drops or delays.  Delayed
    messages leave from one thread when they are due: in order without jitter, as a
    slow link delivers them."""

    def __init__(self, publisher, faults: LinkFaults, sender: str):
        import numpy as np
        self.publisher, self.faults = publisher, faults
        self.rng = np.random.default_rng(list(sender.encode()))
        self.lost = 0
        self._due: list[tuple[float, bytes]] = []
        self._wake = threading.Condition()
        self._closed = False
        self._line = None
        if faults.delay_ms > 0 or faults.jitter_ms > 0:
            self._line = threading.Thread(target=self._deliver, daemon=True)
            self._line.start()

    def put(self, data: bytes) -> None:
        if self.rng.random() < self.faults.loss:
            self.lost += 1
            return
        if self._line is None:
            self.publisher.put(data)
            return
        with self._wake:
            bisect.insort(self._due, (time.monotonic() + self.faults.delay_s(self.rng), data),
                          key=lambda due: due[0])
            self._wake.notify()

    def _deliver(self) -> None:
        with self._wake:
            while not self._closed:
                if not self._due:
                    self._wake.wait()
                    continue
                wait = self._due[0][0] - time.monotonic()
                if wait > 0:
                    self._wake.wait(wait)
                    continue
                _, data = self._due.pop(0)
                self.publisher.put(data)

    def undeclare(self) -> None:
        """Stop the delay line (messages still in it are lost, as on a link that goes
        down) and undeclare the publisher."""
        with self._wake:
            self._closed = True
            self._wake.notify()
        if self._line is not None:
            self._line.join()
        self.publisher.undeclare()


def _endpoints(text: str | None) -> tuple[str, ...] | None:
    if text is None or not text.strip():
        return None
    return tuple(e.strip() for e in text.split(",") if e.strip())


def resolve_settings(connect: str | None = None, mode: str | None = None,
                     listen: str | None = None, site=None, tls: str | None = None,
                     identity: str | None = None) -> MeshSettings:
    """Flags, then environment, then the site's ``[mesh]`` table, then the default."""
    spec = getattr(site, "mesh", None)
    chosen_mode = (mode or os.environ.get("OMMATIDIA_MODE")
                   or (spec.mode if spec else None) or "client")
    if chosen_mode not in MODES:
        raise MeshError(f"mesh mode must be one of {', '.join(MODES)}, got {chosen_mode!r}")
    chosen_connect = (_endpoints(connect) or _endpoints(os.environ.get("OMMATIDIA_CONNECT"))
                      or (tuple(spec.connect) if spec and spec.connect else None)
                      or ((DEFAULT_ENDPOINT,) if chosen_mode == "client" else ()))
    chosen_listen = (_endpoints(listen) or _endpoints(os.environ.get("OMMATIDIA_LISTEN"))
                     or (tuple(spec.listen) if spec and spec.listen else None) or ())
    chosen_tls = (tls or os.environ.get("OMMATIDIA_TLS") or (spec.tls if spec else None)
                  or None)
    return MeshSettings(chosen_mode, chosen_connect, chosen_listen, chosen_tls, identity)


def open_session(settings: MeshSettings):
    """A Zenoh session, or a :class:`MeshError` naming the endpoints when none answers
    (a client fails at once when no router is reachable)."""
    import zenoh
    try:
        return zenoh.open(zenoh.Config.from_json5(json.dumps(settings.zenoh_config())))
    except Exception as err:  # zenoh raises ZError; say where we tried and why
        reason = str(err).split("  at /")[0].strip()  # not Zenoh's Rust source location
        if settings.mode == "client" and "Unable to connect" in reason:
            raise MeshError(f"cannot join the mesh: no router at "
                            f"{', '.join(settings.connect)}; start one with `ommatidia "
                            "router` or point --connect at it") from None
        raise MeshError(f"cannot join the mesh as {settings.mode} "
                        f"(connect {', '.join(settings.connect) or '-'}, "
                        f"listen {', '.join(settings.listen) or '-'}): {reason}") from None


def router_config(listen: str, config_file: str | None = None, tls: str | None = None,
                  site=None) -> dict:
    """The router's configuration: ``config_file`` (JSON5 as JSON) if given, with the
    listen endpoint from the flag; scouting off.  With ``tls`` (a certificate folder)
    it takes only mutual-TLS clients and enforces ``site``'s access control."""
    config: dict = {}
    if config_file:
        path = Path(config_file)
        try:
            config = json.loads(path.read_text())
        except FileNotFoundError:
            raise MeshError(f"{path}: file not found") from None
        except json.JSONDecodeError as err:
            raise MeshError(f"{path}: line {err.lineno}: {err.msg}") from None
    config["mode"] = "router"
    config["listen"] = {"endpoints": [listen]}
    config.setdefault("scouting", {"multicast": {"enabled": False},
                                   "gossip": {"enabled": False}})
    if tls is not None:
        from .access import access_control
        from .certs import ROUTER_ID, check_folder
        if not listen.startswith("tls/"):
            raise MeshError(f"--tls: listen on a tls/ endpoint, got {listen}")
        if site is None:
            raise MeshError("--tls needs --site: the access control comes from the site's "
                            "cameras, drones and graph")
        check_folder(tls, ROUTER_ID)
        config["transport"] = tls_transport(tls, ROUTER_ID, listen=True)
        config["access_control"] = access_control(site)
    return config


class Stop:
    """Set by SIGTERM / SIGINT so a process's loop can finish cleanly (undeclare, close
    the session: without that a Zenoh process can hang at exit)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self.event.set())

    def __bool__(self) -> bool:
        return self.event.is_set()

    def wait(self, seconds: float) -> bool:
        return self.event.wait(seconds)


def run_router(listen: str, config_file: str | None = None, tls: str | None = None,
               site=None) -> int:
    """`ommatidia router`: serve until SIGTERM / Ctrl-C."""
    import zenoh
    stop = Stop()
    config = router_config(listen, config_file, tls, site)
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(config)))
    except Exception as err:
        raise MeshError(f"cannot start a router listening on {listen}: {err}") from None
    print(f"router listening on {listen}"
          + (f", mutual TLS, access control of {site.name}" if tls else ""), flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


def say(text: str) -> None:
    """A line for the operator, on stderr so stdout stays for results."""
    print(text, file=sys.stderr, flush=True)
