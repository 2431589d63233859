"""Mutual TLS and access control: certificates, the router's rules, and real
processes on a router that enforces them."""

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol import TrackerMessage, encode, keys
from services.access import access_control, possible_neighbours
from services.certs import CertError, check_folder, files_of, identities, make_certificates
from services.mesh import MeshError, MeshSettings, open_session, router_config
from services.status import agent_status
from services.up import free_port, wait_for_port
from sim_bridge.site import load_site

from processes import ommatidia, stop

SITE = "street-sparse"


@pytest.fixture(scope="module")
def site():
    return load_site(SITE)


@pytest.fixture(scope="module")
def certs(site, tmp_path_factory):
    folder = tmp_path_factory.mktemp("certs")
    make_certificates(site, folder)
    return str(folder)


@pytest.fixture(scope="module")
def secure_router(certs):
    """A router that takes only mutual-TLS clients of the site CA and enforces the
    site's access control; its endpoint."""
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    proc = ommatidia("router", "--listen", endpoint, "--tls", certs, "--site", SITE)
    assert wait_for_port(port, proc, 20), "router did not come up"
    yield endpoint
    stop(proc)


def session_as(endpoint, certs, identity):
    return open_session(MeshSettings(connect=(endpoint,), tls=certs, identity=identity))


def collect(session, key):
    got = []
    sub = session.declare_subscriber(key, lambda s: got.append(
        (keys.last_chunk(s.key_expr), s.payload.to_bytes())))
    return got, sub


# --- certificates -----------------------------------------------------------------


def test_certs_make_a_ca_and_one_certificate_per_identity(site, tmp_path):
    from cryptography import x509
    from cryptography.x509.oid import NameOID
    made = make_certificates(site, tmp_path)
    assert set(made) == {"router", "sim", "evaluator", "recorder", "view", "status", "cam1",
                         "cam2", "cam3", "cam4", "cam5", "drone1", "drone2"}
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    for agent in made:
        files = files_of(tmp_path, agent)
        cert = x509.load_pem_x509_certificate(files.certificate.read_bytes())
        # the router knows an agent by the common name; the CA signed it
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == agent
        cert.verify_directly_issued_by(ca)
        assert stat.S_IMODE(files.private_key.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "ca.key").stat().st_mode) == 0o600
    # again: the CA is kept, so certificates already on devices stay valid
    before = (tmp_path / "ca.pem").read_bytes()
    make_certificates(site, tmp_path, keep_ca_key=False)
    assert (tmp_path / "ca.pem").read_bytes() == before
    assert not (tmp_path / "ca.key").exists()


def test_missing_certificates_and_bad_settings_are_clear_errors(site, tmp_path, certs):
    with pytest.raises(CertError, match=r"cam9\.pem: file not found"):
        check_folder(certs, "cam9")
    with pytest.raises(MeshError, match=r"ca\.pem: file not found"):
        MeshSettings(connect=("tls/127.0.0.1:1",), tls=str(tmp_path), identity="cam1")
    with pytest.raises(MeshError, match="tls/ endpoints, got tcp/127.0.0.1:1"):
        MeshSettings(connect=("tcp/127.0.0.1:1",), tls=certs, identity="cam1")
    with pytest.raises(MeshError, match="peers would bypass"):
        MeshSettings(mode="peer", connect=("tls/127.0.0.1:1",), tls=certs, identity="cam1")
    with pytest.raises(MeshError, match="--tls needs --site"):
        router_config("tls/127.0.0.1:1", tls=certs)
    with pytest.raises(MeshError, match="listen on a tls/ endpoint"):
        router_config("tcp/127.0.0.1:1", tls=certs, site=site)
    lone = tmp_path / "lone"
    make_certificates(site, lone, keep_ca_key=False)
    (lone / "cam1.pem").unlink()
    with pytest.raises(CertError, match="the site CA is here but not its key"):
        make_certificates(site, lone)  # a new CA would void the devices' certificates
    (tmp_path / "ca.pem").write_text("not a certificate")
    (tmp_path / "ca.key").write_text("nor a key")
    with pytest.raises(CertError, match="not a PEM certificate and key"):
        make_certificates(site, tmp_path)
    bad = subprocess.run([sys.executable, "-m", "services.cli", "camera", SITE, "--id",
                          "cam1", "--tls", str(tmp_path / "none"), "--connect",
                          "tls/127.0.0.1:1"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "none/ca.pem: file not found" in bad.stderr
    assert "Traceback" not in bad.stderr


# --- the rules --------------------------------------------------------------------


def test_possible_neighbours_cover_every_graph_a_site_can_have(site):
    heard = possible_neighbours(site)
    # the street's chain cam1 - cam2 - cam3, the static baseline's ring (cam4, cam5),
    # and any drone: it may fly next to any camera
    assert heard["cam1"] == ["cam2", "cam4", "drone1", "drone2"]
    assert heard["cam2"] == ["cam1", "cam3", "drone1", "drone2"]
    assert heard["drone1"] == ["cam1", "cam2", "cam3", "drone2"]
    for node, others in heard.items():  # links are symmetric
        assert all(node in heard[o] for o in others)
    ring = site.static_baseline()
    for cam in ring.cameras:
        assert set(ring.neighbours_of(cam.id)) <= set(heard[cam.id])


def test_the_rules_know_every_identity_and_deny_the_rest(site):
    acl = access_control(site)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert set(subjects) == set(identities(site)) - {"router"}
    assert all(names == [agent] for agent, names in subjects.items())
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["cam1-publish"]["key_exprs"] == [
        keys.tracks(SITE, "cam1"), keys.estimates(SITE, "cam1"), keys.belief(SITE, "cam1")]
    assert keys.tracks(SITE, "cam3") not in rules["cam1-receive"]["key_exprs"]
    assert keys.pose(SITE, "drone1") in rules["drone1-publish"]["key_exprs"]
    for policy in acl["policies"]:  # every rule a policy names exists
        assert set(policy["rules"]) <= set(rules)


# --- a real router that enforces them ---------------------------------------------


def test_a_client_without_a_valid_certificate_cannot_connect(site, certs, secure_router,
                                                             tmp_path):
    other = tmp_path / "other-ca"
    make_certificates(site, other)  # a CA of its own: the same names, not our site's
    with pytest.raises(MeshError, match="cannot join the mesh"):
        session_as(secure_router, str(other), "cam1")
    # plain TCP to the TLS port, and TLS without a client certificate
    with pytest.raises(MeshError, match="cannot join the mesh"):
        open_session(MeshSettings(connect=(secure_router.replace("tls/", "tcp/"),)))
    import zenoh
    config = MeshSettings(connect=(secure_router,)).zenoh_config()
    config["transport"] = {"link": {"tls": {"root_ca_certificate": f"{certs}/ca.pem"}}}
    with pytest.raises(Exception):
        zenoh.open(zenoh.Config.from_json5(json.dumps(config))).close()
    # with its own certificate it is in
    session_as(secure_router, certs, "cam1").close()


def test_each_agent_publishes_only_on_its_own_keys_and_hears_only_neighbours(
        certs, secure_router):
    cam1, cam2, cam3, evaluator = (session_as(secure_router, certs, i)
                                   for i in ("cam1", "cam2", "cam3", "evaluator"))
    try:
        seen_by_evaluator, s1 = collect(evaluator, keys.all_tracks(SITE))
        seen_by_cam1, s2 = collect(cam1, keys.tracks(SITE, "cam2"))
        cam1_of_cam3, s3 = collect(cam1, keys.tracks(SITE, "cam3"))
        cam1_of_all, s4 = collect(cam1, keys.all_tracks(SITE))  # wider than it may hear
        time.sleep(0.5)
        cam2.put(keys.tracks(SITE, "cam2"), b"cam2's own")
        cam2.put(keys.tracks(SITE, "cam1"), b"cam2 posing as cam1")
        cam3.put(keys.tracks(SITE, "cam3"), b"cam3's own")
        cam2.put(keys.sensor(SITE, "cam1"), b"a fake sensor frame")
        time.sleep(1.0)
        assert sorted(seen_by_evaluator) == [("cam2", b"cam2's own"), ("cam3", b"cam3's own")]
        # cam3 is two hops from cam1: what it says never reaches cam1, not even through a
        # subscription wider than its neighbours' keys
        assert seen_by_cam1 == [("cam2", b"cam2's own")]
        assert cam1_of_cam3 == [] and {sender for sender, _ in cam1_of_all} == {"cam2"}
    finally:
        for s in (cam1, cam2, cam3, evaluator):
            s.close()


def test_a_spoofed_message_changes_no_track(certs, secure_router):
    env = {"OMMATIDIA_TLS": certs, "OMMATIDIA_CONNECT": secure_router}
    cam1 = ommatidia("camera", SITE, "--id", "cam1", env=env)
    try:
        status = session_as(secure_router, certs, "status")
        cam3 = session_as(secure_router, certs, "cam3")
        cam2 = session_as(secure_router, certs, "cam2")
        try:
            give_up = time.monotonic() + 30
            while not any(r["id"] == "cam1" for r in agent_status(status, SITE, 1.0)):
                assert time.monotonic() < give_up, "cam1 not up"
            # cam3 speaks on cam2's key, as cam2: the router drops it, cam1 sees nothing
            cam3.put(keys.tracks(SITE, "cam2"), encode(TrackerMessage.empty("cam2", 0, 0.0)))
            time.sleep(1.0)
            info = next(r for r in agent_status(status, SITE, 2.0) if r["id"] == "cam1")
            assert info["received"] == {} and info["dropped"] == 0
            # the real cam2 on its own key gets through
            cam2.put(keys.tracks(SITE, "cam2"), encode(TrackerMessage.empty("cam2", 0, 0.0)))
            time.sleep(1.0)
            info = next(r for r in agent_status(status, SITE, 2.0) if r["id"] == "cam1")
            assert info["received"] == {"cam2": 1} and info["dropped"] == 0
        finally:
            for s in (status, cam3, cam2):
                s.close()
        assert cam1.poll() is None
    finally:
        stop(cam1)


def test_a_stolen_certificate_speaks_only_as_its_owner(certs, secure_router):
    # the simulator's certificate may publish sensor frames; a camera's may not, and a
    # service's liveliness token under another agent's id is refused
    sim, cam2, status = (session_as(secure_router, certs, i) for i in ("sim", "cam2", "status"))
    cam1 = session_as(secure_router, certs, "cam1")
    try:
        frames, sub = collect(cam1, keys.sensor(SITE, "cam1"))
        token = cam2.liveliness().declare_token(keys.agent(SITE, "cam1"))
        time.sleep(0.5)
        sim.put(keys.sensor(SITE, "cam1"), b"frame")
        cam2.put(keys.sensor(SITE, "cam1"), b"fake")
        time.sleep(1.0)
        assert frames == [("cam1", b"frame")]
        alive = [r.ok.key_expr for r in status.liveliness().get(keys.all_agents(SITE),
                                                               timeout=2.0) if r.ok]
        assert alive == []
        token.undeclare()
    finally:
        for s in (sim, cam2, status, cam1):
            s.close()


def test_up_over_tls_reproduces_run_exactly(tmp_path):
    mesh = subprocess.run([sys.executable, "-m", "services.cli", "up", SITE, "--frames", "40",
                           "--seed", "1", "--tls", "--json", str(tmp_path / "up.json")],
                          capture_output=True, text=True, timeout=240)
    assert mesh.returncode == 0, mesh.stderr[-3000:]
    assert "mutual TLS" in mesh.stderr
    local = subprocess.run([sys.executable, "-m", "services.cli", "run", SITE, "--frames", "40",
                            "--seed", "1", "--json", str(tmp_path / "run.json"), "--plot",
                            "none", "--quiet"], capture_output=True, text=True, timeout=240)
    assert local.returncode == 0, local.stderr
    a = json.loads((tmp_path / "up.json").read_text())
    b = json.loads((tmp_path / "run.json").read_text())
    assert a["frames"] == b["frames"] == 40 and a["tracking"] == b["tracking"]


def test_the_certs_command_and_status_over_tls(tmp_path):
    made = subprocess.run([sys.executable, "-m", "services.cli", "certs", SITE, "--out",
                           str(tmp_path), "--router-name", "10.0.0.7",
                           "--router-name", "mesh.example"],
                          capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    from cryptography import x509
    cert = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(n.value) for n in names] == ["10.0.0.7", "mesh.example"]
    port = free_port()
    # the router's certificate must answer to the name the clients use: here 127.0.0.1
    # is not among them, so localhost-named certificates are made for this run
    local = tmp_path / "local"
    assert subprocess.run([sys.executable, "-m", "services.cli", "certs", SITE, "--out",
                           str(local)], capture_output=True, timeout=60).returncode == 0
    endpoint = f"tls/127.0.0.1:{port}"
    router = ommatidia("router", "--listen", endpoint, "--tls", str(local), "--site", SITE)
    env = {"OMMATIDIA_TLS": str(local), "OMMATIDIA_CONNECT": endpoint}
    cam = None
    try:
        assert wait_for_port(port, router, 20)
        cam = ommatidia("camera", SITE, "--id", "cam2", env=env)
        give_up = time.monotonic() + 30
        while True:
            out = subprocess.run([sys.executable, "-m", "services.cli", "status", "--site",
                                  SITE], capture_output=True, text=True, timeout=60,
                                 env={**os.environ, **env})
            if "cam2" in out.stdout or time.monotonic() > give_up:
                break
        assert out.returncode == 0 and "cam2" in out.stdout and "camera" in out.stdout
    finally:
        stop(*(p for p in (cam, router) if p is not None))


def test_drones_fly_and_track_over_tls(tmp_path):
    # drones publish their poses and hear every camera as they move: the rules allow it
    mesh = subprocess.run([sys.executable, "-m", "services.cli", "up", SITE, "--drones", "2",
                           "--frames", "16", "--tls", "--json", str(tmp_path / "up.json")],
                          capture_output=True, text=True, timeout=240)
    assert mesh.returncode == 0, mesh.stderr[-3000:]
    record = json.loads((tmp_path / "up.json").read_text())
    assert not record["interrupted"]
    assert record["drones"]["frames_reported"] == {"drone1": 16, "drone2": 16}
    assert record["tracking"]["ground_plane"]["mota"] > 50.0


def test_up_completes_a_certificate_folder_with_the_same_ca(site, tmp_path):
    from services.up import certificates
    make_certificates(site, tmp_path)
    ca = (tmp_path / "ca.pem").read_bytes()
    (tmp_path / "drone2.key").unlink()
    with certificates(site, str(tmp_path)) as folder:
        assert folder == str(tmp_path.resolve())
        assert (tmp_path / "drone2.key").is_file()
    assert (tmp_path / "ca.pem").read_bytes() == ca
    with certificates(site, "") as temporary:  # throw-away certificates, removed after
        assert (Path(temporary) / "cam1.pem").is_file()
    assert not Path(temporary).exists()
    with certificates(site, None) as nothing:
        assert nothing is None


@pytest.mark.parametrize("args, says", [
    (["router", "--listen", "tls/127.0.0.1:1", "--tls", "{certs}"], "--tls needs --site"),
    (["router", "--listen", "tcp/127.0.0.1:1", "--tls", "{certs}", "--site", SITE],
     "listen on a tls/ endpoint"),
    (["router", "--listen", "tls/127.0.0.1:1", "--tls", "{certs}/nowhere", "--site", SITE],
     "nowhere/ca.pem: file not found"),
    (["certs", SITE, "--out", "/proc/no-such-place"], "cannot create the folder"),
    (["status", "--tls", "{certs}", "--connect", "tcp/127.0.0.1:1"], "tls/ endpoints"),
])
def test_tls_mistakes_on_the_command_line_are_one_clear_line(certs, args, says):
    done = subprocess.run([sys.executable, "-m", "services.cli",
                           *(a.replace("{certs}", certs) for a in args)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and says in done.stderr, done.stderr
    assert "Traceback" not in done.stderr
