"""Throw-away certificates for the TLS tests, made at run time with ``cryptography``: a CA, a server certificate for
the loopback address, client certificates, and a second CA that signs nothing the server trusts."""

from __future__ import annotations

import datetime as dt
import ipaddress
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


@dataclass(frozen=True)
class Pair:
    """A certificate and its key on disk (PEM)."""

    cert: Path
    key: Path


def _key():
    return ec.generate_private_key(ec.SECP256R1())


def _write(root: Path, name: str, cert: x509.Certificate, key) -> Pair:
    c, k = root / f"{name}.crt", root / f"{name}.key"
    c.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    k.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    return Pair(c, k)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _builder(subject: str, issuer: x509.Name, public_key) -> x509.CertificateBuilder:
    now = dt.datetime.now(dt.timezone.utc)
    return (x509.CertificateBuilder().subject_name(_name(subject)).issuer_name(issuer).public_key(public_key)
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=2)))  # fmt: skip


def make_ca(root: Path, name: str) -> tuple[Pair, x509.Certificate, object]:
    key = _key()
    cert = (_builder(name, _name(name), key.public_key()).add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))  # fmt: skip
    return _write(root, name, cert, key), cert, key


def make_leaf(root: Path, name: str, ca_cert: x509.Certificate, ca_key, server: bool) -> Pair:
    key = _key()
    b = _builder(name, ca_cert.subject, key.public_key()).add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
    if server:
        b = b.add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        b = b.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
    else:
        b = b.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
    return _write(root, name, b.sign(ca_key, hashes.SHA256()), key)


@dataclass(frozen=True)
class Certs:
    """ca: the CA the server and its clients trust; server: its certificate for 127.0.0.1 / localhost;
    client: a client certificate of ``ca``; other_ca: an unrelated CA; stranger: a client certificate of ``other_ca``."""

    ca: Pair
    server: Pair
    client: Pair
    other_ca: Pair
    stranger: Pair


def make_certs(root: Path) -> Certs:
    root.mkdir(parents=True, exist_ok=True)
    ca, ca_cert, ca_key = make_ca(root, "test-ca")
    other, other_cert, other_key = make_ca(root, "other-ca")
    return Certs(ca, make_leaf(root, "server", ca_cert, ca_key, server=True), make_leaf(root, "client", ca_cert, ca_key, server=False),
                 other, make_leaf(root, "stranger", other_cert, other_key, server=False))  # fmt: skip
