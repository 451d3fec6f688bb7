"""TLS material for links across machines: a CA, the router's certificate, one certificate per identity.

    spf credentials --actors 4 --tls --host router.lab.example --out deploy/

writes ``tls/ca.pem`` (the root every side trusts), ``tls/ca-key.pem`` (keep it off the machines: it
signs new identities), ``tls/router.pem`` + ``router-key.pem`` (the router's, naming the hosts actors
dial) and ``tls/<identity>.pem`` + ``<identity>-key.pem`` for the learner, the recorder and each
``actor-<id>``. Zenoh's TLS link (rustls) checks the router's certificate against ``ca.pem`` and its
name against the host dialled; with mutual TLS (``bus.tls_mtls``) the router also refuses any client
whose certificate the CA did not sign, and its ACL (``router_config``) tells the identities apart by the
certificate's common name. Keys are EC P-256; every certificate may serve and dial
(serverAuth and clientAuth), since a peer does both.
"""
from __future__ import annotations

import datetime
import ipaddress
from pathlib import Path

VALID_DAYS = 825  # the longest validity TLS clients accept for a leaf certificate


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _name(common_name: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "spf"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _san(hosts: list[str]):
    from cryptography import x509

    names = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _builder(subject, issuer, public_key):
    from cryptography import x509

    now = datetime.datetime.now(datetime.timezone.utc)
    return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(public_key)
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=VALID_DAYS)))


def make_ca(common_name: str = "spf CA"):
    """(key, certificate) of a new self-signed CA that may sign leaf certificates only."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    key = _key()
    cert = (_builder(_name(common_name), _name(common_name), key.public_key())
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def issue(ca_key, ca_cert, identity: str, hosts: list[str]):
    """(key, certificate) for ``identity``, signed by the CA, valid for the names in ``hosts``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = _key()
    cert = (_builder(_name(identity), ca_cert.subject, key.public_key())
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_san(hosts or [identity]), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def _write(folder: Path, stem: str, key, cert) -> None:
    from cryptography.hazmat.primitives import serialization

    (folder / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path = folder / f"{stem}-key.pem"
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    key_path.chmod(0o600)


def write_tls(folder: str | Path, identities: list[str], router_hosts: list[str]) -> Path:
    """A CA, the router's certificate for ``router_hosts`` and one per identity, as PEM files in ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ca_key, ca_cert = make_ca()
    _write(folder, "ca", ca_key, ca_cert)
    _write(folder, "router", *issue(ca_key, ca_cert, "router", router_hosts))
    for identity in identities:
        _write(folder, identity, *issue(ca_key, ca_cert, identity, [identity]))
    return folder


def router_config(listen: str, folder: str | Path, actor_ids: list[str], envs: int = 1) -> str:
    """A Zenoh router config (JSON5) listening on ``listen`` (``tls/0.0.0.0:7447``) with ``folder``'s files, mutual
    TLS, and the per-identity ACL (``acl.access_control``) whose subjects are certificate common names: the
    learner's, the recorder's and each ``actor-<id>``'s, so a certificate can do only its identity's part."""
    import json

    from . import acl

    folder = Path(folder)
    link = {"root_ca_certificate": str(folder / "ca.pem"), "listen_certificate": str(folder / "router.pem"),
            "listen_private_key": str(folder / "router-key.pem"), "enable_mtls": True}
    config = {"mode": "router", "listen": {"endpoints": [listen]}, "scouting": {"multicast": {"enabled": False}},
              "transport": {"link": {"tls": link}},
              "access_control": acl.access_control(actor_ids, envs, matched_by=acl.BY_CERTIFICATE)}
    header = ("/// Zenoh router on a TLS link with mutual TLS (a client needs a certificate signed by ca.pem) and a\n"
              "/// per-identity access-control list whose subjects are certificate common names: learner, recorder\n"
              f"/// and actor-<id> for actor ids {', '.join(actor_ids)} (each actor may put only on its own keys).\n"
              "/// Generated by `spf credentials --tls`; the rules: services/protocol/acl.py. Each service sets\n"
              "/// SPF_BUS__TLS_ROOT_CA, SPF_BUS__TLS_CERTIFICATE, SPF_BUS__TLS_PRIVATE_KEY, "
              "SPF_BUS__TLS_MTLS=true and\n"
              "/// connects to tls/HOST:PORT; docs/deploy.md (\"Across machines: TLS with per-identity access\").\n")
    return header + json.dumps(config, indent=2) + "\n"
