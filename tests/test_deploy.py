"""The deployment files in deploy/: every command they run is a valid `ommatidia`
invocation on a site that loads, the image installs the project, and the Zenoh
configurations open real sessions (on loopback only)."""

from __future__ import annotations

import json
import re
import shlex
import socket
import tomllib
from pathlib import Path

import pytest
import yaml

from services.cli import build_parser
from services.mesh import MeshSettings, router_config
from sim_bridge.site import SCENES_DIR, load_site

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "compose.yaml"
DOCKERFILE = DEPLOY / "Dockerfile"
SYSTEMD = DEPLOY / "systemd"
ZENOH = DEPLOY / "zenoh"

MESH_SERVICES = {"certs", "router", "sim", "cam1", "cam2", "cam3", "drone1", "drone2", "evaluator"}
SCENE = "street-busy"


def parse_cli(argv: list[str], who: str):
    """`ommatidia ARGV` as the CLI would parse it; a failure names the caller."""
    try:
        return build_parser().parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"{who}: `ommatidia {shlex.join(argv)}` is not a valid command "
                    f"(argparse exit {exc.code})")


# -- Dockerfile -------------------------------------------------------------------------
def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order, continuation lines joined, comments dropped."""
    out, pending = [], ""
    for line in DOCKERFILE.read_text().splitlines():
        stripped = line.strip()
        if not pending and (not stripped or stripped.startswith("#")):
            continue
        if pending and stripped.startswith("#"):
            continue
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        full = pending + stripped
        pending = ""
        op, _, rest = full.partition(" ")
        out.append((op.upper(), rest.strip()))
    assert not pending, "Dockerfile ends inside a continued line"
    return out


def dockerfile_last(op: str):
    values = [rest for name, rest in dockerfile_instructions() if name == op]
    assert values, f"Dockerfile has no {op}"
    return values[-1]


def image_entrypoint() -> list[str]:
    return json.loads(dockerfile_last("ENTRYPOINT"))


def test_dockerfile_entrypoint_and_default_command():
    assert image_entrypoint() == ["ommatidia"]
    assert json.loads(dockerfile_last("CMD")) == ["--help"]


def test_dockerfile_base_user_and_install():
    ins = dockerfile_instructions()
    assert ins[0] == ("FROM", "python:3.11-slim")
    user = dockerfile_last("USER")
    assert user not in ("root", "0"), "the image must not run as root"
    runs = [rest for op, rest in ins if op == "RUN"]
    assert any(re.search(r"pip install --no-cache-dir \.(\s|$)", r) for r in runs), \
        "the image must `pip install --no-cache-dir .` the project"
    # the install runs after the sources are copied, and as root (before USER)
    ops = [op for op, _ in ins]
    install = next(i for i, (op, rest) in enumerate(ins)
                   if op == "RUN" and "pip install --no-cache-dir ." in rest)
    assert max(i for i, op in enumerate(ops) if op == "COPY") < install < ops.index("USER")


def test_dockerfile_copies_every_package():
    """Only what the package needs is copied: pyproject, its readme, every package."""
    copied = set()
    for op, rest in dockerfile_instructions():
        if op == "COPY":
            *sources, _dest = rest.split()
            copied.update(s for s in sources if not s.startswith("--"))
    for src in copied:
        assert (ROOT / src).exists(), f"Dockerfile copies {src}, which is not in the repository"
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    needed = {"pyproject.toml", project["project"]["readme"]}
    needed |= {pkg.split(".")[0] for pkg in project["tool"]["setuptools"]["packages"]}
    assert needed <= copied, f"Dockerfile does not copy {sorted(needed - copied)}"


# -- compose ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def compose() -> dict:
    data = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(data, dict) and isinstance(data.get("services"), dict)
    return data


def environment(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: str(v) for k, v in env.items()}


def service_argv(name: str, service: dict) -> list[str]:
    entrypoint = service.get("entrypoint", image_entrypoint())
    if isinstance(entrypoint, str):
        entrypoint = shlex.split(entrypoint)
    assert entrypoint == ["ommatidia"], f"{name}: entrypoint {entrypoint}"
    command = service.get("command")
    assert isinstance(command, list) and command, f"{name}: command should be a list"
    return [str(part) for part in command]


def test_compose_services(compose):
    assert set(compose["services"]) == MESH_SERVICES


def test_compose_builds_the_image_from_the_repository(compose):
    for name, service in compose["services"].items():
        build = service.get("build")
        assert isinstance(build, dict), f"{name}: no build section"
        context = (DEPLOY / build["context"]).resolve()
        assert context == ROOT, f"{name}: build context {context}"
        assert (context / build["dockerfile"]).resolve() == DOCKERFILE, name


def test_compose_commands_are_valid(compose):
    site = load_site(SCENE)
    cameras = {c.id for c in site.cameras}
    drones = [d.id for d in site.drones]
    seen_cameras, seen_drones, sims = set(), {}, []
    for name, service in compose["services"].items():
        args = parse_cli(service_argv(name, service), name)
        if args.command == "router":
            assert args.listen == "tls/0.0.0.0:7447", name
            assert args.tls == "/certs" and load_site(args.site).name == site.name, name
            continue
        if args.command == "certs":
            assert args.out == "/certs" and load_site(args.scene).name == site.name, name
            continue
        assert args.command in ("sim", "camera", "drone", "evaluate"), f"{name}: {args.command}"
        assert load_site(args.scene).name == site.name, f"{name}: site {args.scene}"
        if args.command == "camera":
            assert args.id in cameras, f"{name}: camera {args.id} is not in {SCENE}"
            assert args.id not in seen_cameras, f"{name}: second agent for {args.id}"
            seen_cameras.add(args.id)
        if args.command == "drone":
            assert args.id in drones, f"{name}: drone {args.id} is not in {SCENE}"
            assert args.id not in seen_drones, f"{name}: second agent for {args.id}"
            assert args.goto is None, f"{name}: a mesh drone does not --goto"
            seen_drones[args.id] = args.mavlink
        if args.command == "sim":
            sims.append(args)
        # over mutual TLS, with the certificates the certs service made
        env = environment(service)
        assert env.get("OMMATIDIA_CONNECT") == "tls/router:7447", name
        assert env.get("OMMATIDIA_TLS") == "/certs", name
        assert "certs:/certs:ro" in service.get("volumes", []), f"{name}: no certificates"
        depends = service.get("depends_on") or {}
        assert "router" in depends, f"{name}: does not depend on the router"
    # the sim waits for every camera of the site: each needs its agent
    assert seen_cameras == cameras
    # one sim serves every drone's autopilot (ArduPilot style: TCP base + 10 i, on all
    # interfaces) and each drone agent connects to its own
    (sim,) = sims
    assert not sim.no_drones and sim.mavlink_host == "0.0.0.0"
    assert (sim.autopilot or site.flight.autopilot) == "ardupilot"
    base = sim.mavlink_base_port or 5760
    assert seen_drones == {d: f"tcp:sim:{base + 10 * i}" for i, d in enumerate(drones)}


def test_compose_router_config_is_mounted(compose):
    router = compose["services"]["router"]
    args = parse_cli(service_argv("router", router), "router")
    mounts = {}
    for vol in router.get("volumes", []):
        source, target = vol.split(":")[:2]
        mounts[target] = source
    assert args.config in mounts, f"router: {args.config} is not mounted"
    assert (DEPLOY / mounts[args.config]).resolve() == ZENOH / "router.json"


def test_compose_evaluator_writes_to_the_volume(compose):
    evaluator = compose["services"]["evaluator"]
    args = parse_cli(service_argv("evaluator", evaluator), "evaluator")
    assert args.json == "/data/metrics.json"
    targets = {vol.split(":")[1] for vol in evaluator.get("volumes", [])}
    assert "/data" in targets
    for vol in evaluator["volumes"]:
        source = vol.split(":")[0]
        if not source.startswith((".", "/")):  # a named volume must be declared
            assert source in (compose.get("volumes") or {}), f"volume {source} undeclared"


# -- systemd ----------------------------------------------------------------------------
def unit_entries(path: Path) -> dict[str, list[str]]:
    """`Section.Key` -> values (systemd allows a key more than once)."""
    entries: dict[str, list[str]] = {}
    section = None
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, sep, value = line.partition("=")
        assert sep and section, f"{path.name}: bad line {line!r}"
        entries.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return entries


def env_file(text: str) -> dict[str, str]:
    env = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            env[key.strip()] = value.strip()
    return env


def expand(cmdline: str, env: dict[str, str], instance: str | None = None) -> list[str]:
    """ExecStart as systemd runs it: %i, ${VAR} (one word) and $VAR alone (split)."""
    if instance is not None:
        cmdline = cmdline.replace("%i", instance)
    argv = []
    for word in cmdline.split():
        alone = re.fullmatch(r"\$(\w+)", word)
        if alone:
            argv += env.get(alone.group(1), "").split()
        else:
            argv.append(re.sub(r"\$\{(\w+)\}", lambda m: env.get(m.group(1), ""), word))
    return argv


def check_service_section(units: dict[str, list[str]], name: str) -> None:
    assert units.get("Service.Restart") == ["on-failure"], name
    user = units.get("Service.User", [""])[-1]
    assert user and user not in ("root", "0"), f"{name}: needs a dedicated user"
    assert units.get("Install.WantedBy") == ["multi-user.target"], name


def check_agent_unit(unit: str, env_example: str, instance: str, extra_var: str,
                     extra: str) -> list:
    """The parsed `ommatidia` command lines of an agent unit, as systemd runs it for
    ``instance`` with the example environment, without and with ``extra`` flags."""
    units = unit_entries(SYSTEMD / unit)
    check_service_section(units, unit)
    assert units["Service.EnvironmentFile"] == [f"/etc/ommatidia/{env_example.split('.')[0]}.env"]
    (exec_start,) = units["Service.ExecStart"]
    assert "--id %i" in exec_start
    example = env_file((SYSTEMD / env_example).read_text())
    assert {"OMMATIDIA_SITE", "OMMATIDIA_CONNECT"} <= example.keys()
    site_file = str(SCENES_DIR / f"{SCENE}.toml")
    parsed = []
    for more in ("", extra):
        env = {**example, "OMMATIDIA_SITE": site_file}
        if more:
            env[extra_var] = more
        argv = expand(exec_start, env, instance=instance)
        assert argv[0] == "/opt/ommatidia/bin/ommatidia"
        args = parse_cli(argv[1:], f"{unit} ({instance})")
        assert args.id == instance and args.scene == site_file
        parsed.append(args)
    return parsed


def test_camera_unit_runs_a_camera_of_the_site():
    plain, extra = check_agent_unit("ommatidia-camera@.service", "camera.env.example", "cam2",
                                    "OMMATIDIA_CAMERA_ARGS", "--deadline-ms 150 --realtime")
    assert plain.command == extra.command == "camera"
    assert "cam2" in {c.id for c in load_site(plain.scene).cameras}
    assert not plain.realtime and extra.realtime


def test_drone_unit_runs_a_drone_of_the_site():
    plain, extra = check_agent_unit("ommatidia-drone@.service", "drone.env.example", "drone1",
                                    "OMMATIDIA_DRONE_ARGS", "--on-exit hold --viewpoints mesh")
    assert plain.command == extra.command == "drone"
    assert "drone1" in {d.id for d in load_site(plain.scene).drones}
    example = env_file((SYSTEMD / "drone.env.example").read_text())
    assert plain.mavlink == example["OMMATIDIA_MAVLINK"]
    assert (plain.on_exit, extra.on_exit) == ("land", "hold")
    assert extra.viewpoints == "mesh"
    # SIGTERM makes the agent land: systemd must wait for a landing from the ceiling
    units = unit_entries(SYSTEMD / "ommatidia-drone@.service")
    flight = load_site(plain.scene).flight
    landing_s = flight.max_altitude_m / flight.land_speed_m_s
    assert float(units["Service.TimeoutStopSec"][0]) >= landing_s + 10.0


def test_camera_env_example_endpoints():
    example = env_file((SYSTEMD / "camera.env.example").read_text())
    for endpoint in example["OMMATIDIA_CONNECT"].split(","):
        assert re.fullmatch(r"tls/[\w.\-]+:\d+", endpoint.strip()), endpoint
    assert example["OMMATIDIA_TLS"] == "/etc/ommatidia/certs"


def test_router_unit_runs_a_router():
    units = unit_entries(SYSTEMD / "ommatidia-router.service")
    check_service_section(units, "router unit")
    env = env_file("\n".join(units.get("Service.Environment", [])))
    (exec_start,) = units["Service.ExecStart"]
    argv = expand(exec_start, env)
    assert argv[0] == "/opt/ommatidia/bin/ommatidia"
    args = parse_cli(argv[1:], "ommatidia-router.service")
    assert args.command == "router"
    assert args.listen == "tls/0.0.0.0:7447"
    assert args.config == "/etc/ommatidia/router.json"
    assert args.tls == "/etc/ommatidia/certs" and args.site == "/etc/ommatidia/site.toml"


# -- Zenoh configurations ---------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_client_config_matches_the_processes():
    """client.json says what an `ommatidia` process opens by default."""
    client = json.loads((ZENOH / "client.json").read_text())
    default = MeshSettings().zenoh_config()
    assert client["mode"] == default["mode"] == "client"
    assert client["connect"]["endpoints"] == default["connect"]["endpoints"]
    assert client["scouting"] == default["scouting"]


@pytest.mark.timeout(30)
def test_zenoh_configs_open_real_sessions():
    import zenoh
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    # as the brief's plain check and as `ommatidia router --config` builds it
    raw = json.loads((ZENOH / "router.json").read_text())
    raw.update(mode="router", listen={"endpoints": ["tcp/127.0.0.1:0"]})
    zenoh.open(zenoh.Config.from_json5(json.dumps(raw))).close()

    router = zenoh.open(zenoh.Config.from_json5(
        json.dumps(router_config(endpoint, str(ZENOH / "router.json")))))
    try:
        client_cfg = json.loads((ZENOH / "client.json").read_text())
        client_cfg["connect"]["endpoints"] = [endpoint]
        # a client fails at once when no router answers: opening proves the connection
        client = zenoh.open(zenoh.Config.from_json5(json.dumps(client_cfg)))
        try:
            assert str(router.info.zid()) in {str(z) for z in client.info.routers_zid()}
        finally:
            client.close()
    finally:
        router.close()


@pytest.mark.timeout(60)
def test_compose_tls_chain_works_for_real(compose, tmp_path):
    """The compose file's certs command, its router's TLS and access control, and an
    agent's environment: a camera joins; the same camera with another site's
    certificates does not."""
    import zenoh
    from services.cli import main
    from services.mesh import MeshError, open_session, resolve_settings
    services = compose["services"]
    certs = parse_cli(service_argv("certs", services["certs"]), "certs")
    assert main(["certs", certs.scene, "--out", str(tmp_path / "certs")]) == 0
    router_args = parse_cli(service_argv("router", services["router"]), "router")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(router_config(
        endpoint, str(ZENOH / "router.json"), str(tmp_path / "certs"),
        load_site(router_args.site)))))
    try:
        cam = open_session(resolve_settings(endpoint, "client", tls=str(tmp_path / "certs"),
                                            identity="cam1"))
        try:
            assert str(router.info.zid()) in {str(z) for z in cam.info.routers_zid()}
        finally:
            cam.close()
        assert main(["certs", certs.scene, "--out", str(tmp_path / "other")]) == 0
        with pytest.raises(MeshError):
            open_session(resolve_settings(endpoint, "client", tls=str(tmp_path / "other"),
                                          identity="cam1"))
    finally:
        router.close()
