"""`ommatidia certs`: a site's certificate authority and one certificate per agent.

The mesh's mutual TLS rests on one site CA: the router accepts a client only
if its certificate was signed by that CA, and the client accepts the router on the
same terms.  The certificate's common name is the agent's id (``cam1``, ``drone2``,
``sim``, ...): the router's access control (:mod:`services.access`) knows an agent by
it, so a camera holding ``cam2.pem`` can speak only as ``cam2``.

Keys are ECDSA P-256 (small, fast handshakes on edge devices, accepted by the rustls
stack under Zenoh), written PKCS #8 and readable by the owner only.  The CA key is
what an attacker would need to mint an identity: keep it off the devices
(``--no-ca-key`` leaves it out of the folder after signing, so each device gets its
own certificate and key and only ``ca.pem``).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from drone_agent.flight import SIGNING_KEY_SUFFIX, write_signing_key
from sim_bridge.site import Site

from .mesh import MeshError

CA_NAME = "ca"
ROUTER_ID = "router"
#: the services' identities besides the site's cameras and drones
SERVICE_IDS = (ROUTER_ID, "sim", "evaluator", "recorder", "view", "status")
#: names the router's certificate answers to unless told others (local runs, compose)
DEFAULT_ROUTER_NAMES = ("localhost", "127.0.0.1", "router")


class CertError(MeshError):
    """Certificates could not be made or found; the message names the file.  A mesh
    error: without its certificates a process cannot join."""


@dataclass(frozen=True)
class AgentFiles:
    """Where one identity's certificate and private key lie."""

    certificate: Path
    private_key: Path


def identities(site: Site) -> list[str]:
    """Every id that joins this site's mesh: the services, every camera (the static
    baseline's too) and every drone."""
    ids = [*SERVICE_IDS, *(c.id for c in site.cameras),
           *(c.id for c in site.baseline_cameras), *(d.id for d in site.drones)]
    return list(dict.fromkeys(ids))


def files_of(folder: str | Path, agent_id: str) -> AgentFiles:
    folder = Path(folder)
    return AgentFiles(folder / f"{agent_id}.pem", folder / f"{agent_id}.key")


def ca_certificate(folder: str | Path) -> Path:
    return Path(folder) / f"{CA_NAME}.pem"


def missing(folder: str | Path, ids: list[str], drones: list[str] = ()) -> list[Path]:
    """The files of the CA, of ``ids`` and the signing keys of ``drones`` that
    ``folder`` lacks."""
    paths = [ca_certificate(folder)]
    for agent_id in ids:
        files = files_of(folder, agent_id)
        paths += [files.certificate, files.private_key]
    paths += [Path(folder) / f"{d}{SIGNING_KEY_SUFFIX}" for d in drones]
    return [p for p in paths if not p.is_file()]


def check_folder(folder: str | Path, agent_id: str) -> None:
    """A :class:`CertError` naming the first of the CA certificate and ``agent_id``'s
    files that ``folder`` lacks (before any connection is tried)."""
    for path in missing(folder, [agent_id]):
        raise CertError(f"{path}: file not found (make it with `ommatidia certs SITE "
                        f"--out {folder}`)")


def _name(common_name: str, site: str):
    from cryptography.x509.oid import NameOID
    from cryptography import x509
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"ommatidia {site}"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _alt_names(names: tuple[str, ...]):
    from cryptography import x509
    out = []
    for name in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            out.append(x509.DNSName(name))
    return x509.SubjectAlternativeName(out)


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_cert(path: Path, cert) -> None:
    from cryptography.hazmat.primitives import serialization
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _signed(subject, public_key, issuer, issuer_key, days: int, *, ca: bool,
            alt_names: tuple[str, ...] = ()):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer)
               .public_key(public_key).serial_number(x509.random_serial_number())
               # an hour back: devices whose clocks run a little behind still accept it
               .not_valid_before(now - datetime.timedelta(hours=1))
               .not_valid_after(now + datetime.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None),
                              critical=True)
               .add_extension(x509.KeyUsage(
                   digital_signature=not ca, key_cert_sign=ca, crl_sign=ca,
                   content_commitment=False, key_encipherment=False, data_encipherment=False,
                   key_agreement=False, encipher_only=False, decipher_only=False),
                   critical=True)
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(public_key),
                              critical=False))
    if not ca:
        # every agent is a TLS client of the router; the router is also a server, and
        # rustls wants a subject alternative name to check a server's name against
        builder = (builder.add_extension(x509.ExtendedKeyUsage(
            [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(_alt_names(alt_names or ("localhost",)), critical=False))
    return builder.sign(issuer_key, hashes.SHA256())


def make_certificates(site: Site, out: str | Path, days: int = 365,
                      router_names: tuple[str, ...] = DEFAULT_ROUTER_NAMES,
                      keep_ca_key: bool = True) -> list[str]:
    """A new CA in ``out`` (``ca.pem``, ``ca.key``) and a certificate and key per
    identity of the site (``<id>.pem``, ``<id>.key``); the ids made.  Every drone also
    gets a MAVLink 2 signing key (``<drone>.signing.key``, kept if there is one).  An existing CA in
    ``out`` is reused, so adding a camera to the site and running it again keeps the
    other devices' certificates valid."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    if days < 1:
        raise CertError(f"--days must be at least 1, got {days}")
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise CertError(f"{out}: cannot create the folder: {err.strerror}") from None
    ca_pem, ca_key_path = ca_certificate(out), out / f"{CA_NAME}.key"
    if ca_pem.is_file() and not ca_key_path.is_file():
        # a new CA here would silently void every certificate already on the devices
        raise CertError(f"{ca_pem}: the site CA is here but not its key {ca_key_path.name} "
                        "(removed with --no-ca-key?): put the key back to sign more "
                        "certificates, or use an empty folder for a new CA")
    if ca_pem.is_file():
        try:
            ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), None)
            ca_cert = x509.load_pem_x509_certificate(ca_pem.read_bytes())
        except ValueError as err:
            raise CertError(f"{out}: ca.pem / ca.key are not a PEM certificate and key: "
                            f"{err}") from None
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        name = _name(f"ommatidia {site.name} CA", site.name)
        ca_cert = _signed(name, ca_key.public_key(), name, ca_key, days * 10, ca=True)
        _write_key(ca_key_path, ca_key)
        _write_cert(ca_pem, ca_cert)
    made = identities(site)
    for agent_id in made:
        key = ec.generate_private_key(ec.SECP256R1())
        names = router_names if agent_id == ROUTER_ID else (agent_id,)
        cert = _signed(_name(agent_id, site.name), key.public_key(), ca_cert.subject, ca_key,
                       days, ca=False, alt_names=names)
        files = files_of(out, agent_id)
        _write_key(files.private_key, key)
        _write_cert(files.certificate, cert)
    for drone in site.drones:  # MAVLink 2 signing between drone agent and autopilot
        write_signing_key(out / f"{drone.id}{SIGNING_KEY_SUFFIX}")
    if not keep_ca_key:
        ca_key_path.unlink()
    return made
