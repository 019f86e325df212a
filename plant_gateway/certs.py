"""Self-signed OPC UA application certificates: `glyco-guard opcua cert --out DIR --name NAME`.

OPC UA authenticates applications, not users, by X.509 certificates whose SubjectAltName carries the
application URI; asyncua refuses a peer whose certificate URI does not match the URI it announces,
so the URI goes in the SAN (and the caller gives the same URI to its client or server). The key is
written with mode 0600 from the start (never world-readable, not even for a moment), and no key
material is ever printed. Plain Python on `cryptography`, so a plant's OT team can read what it does.
"""
from __future__ import annotations

import datetime
import os
import re
import socket
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
KEY_BITS = 2048          # Basic256Sha256 and Aes256Sha256RsaPss: RSA 2048..4096
MAX_DAYS = 3650


class CertError(ValueError):
    """A certificate request that cannot be made (bad name, URI or lifetime, existing files)."""


@dataclass(frozen=True)
class CertPaths:
    cert: Path          # DER
    key: Path           # PEM, unencrypted, mode 0600


def default_uri(name: str) -> str:
    """The application URI when none is given: unique per name and host."""
    return f"urn:glyco_guard:{socket.gethostname()}:{name}"


def cert_paths(out: Path | str, name: str) -> CertPaths:
    out = Path(out)
    return CertPaths(out / f"{name}_cert.der", out / f"{name}_key.pem")


def _check(name: str, uri: str, days: int) -> None:
    if not NAME_RE.match(name or ""):
        raise CertError(f"--name: letters, digits, '_', '.', '-' (at most 64), got {name!r}")
    if not uri or ":" not in uri or any(c.isspace() for c in uri):
        raise CertError(f"--uri: an application URI such as urn:site:host:app, got {uri!r}")
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= MAX_DAYS:
        raise CertError(f"--days: an integer in [1, {MAX_DAYS}], got {days!r}")


def build_certificate(name: str, uri: str, days: int, hostnames=("localhost",),
                      key_bits: int = KEY_BITS) -> tuple[x509.Certificate, rsa.RSAPrivateKey]:
    """A self-signed certificate for an OPC UA application (client and server use): the URI and the
    host names in the SAN, the key usages OPC UA Part 6 asks of an application instance certificate."""
    _check(name, uri, days)
    key = rsa.generate_private_key(public_exponent=65537, key_size=key_bits)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "glyco_guard")])
    now = datetime.datetime.now(datetime.timezone.utc)
    san = [x509.UniformResourceIdentifier(uri)] + [x509.DNSName(h) for h in hostnames]
    builder = (
        x509.CertificateBuilder()
        .subject_name(subject).issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))   # peers' clocks differ a little
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=True,
                                     key_encipherment=True, data_encipherment=True,
                                     key_agreement=False, key_cert_sign=False, crl_sign=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    return builder.sign(key, hashes.SHA256()), key


def write_certificate(out: Path | str, name: str, uri: str | None = None, days: int = 365,
                      hostnames=("localhost",), overwrite: bool = False) -> CertPaths:
    """Write DIR/NAME_cert.der and DIR/NAME_key.pem (0600); refuses to replace existing files
    unless `overwrite` (replacing a plant's key silently would lock the gateway out)."""
    uri = uri or default_uri(name)
    paths = cert_paths(out, name)
    cert, key = build_certificate(name, uri, days, hostnames)
    if not overwrite:
        existing = [str(p) for p in (paths.cert, paths.key) if p.exists()]
        if existing:
            raise CertError(f"{', '.join(existing)}: exists (give --force to replace)")
    paths.cert.parent.mkdir(parents=True, exist_ok=True)
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.TraditionalOpenSSL,
                            serialization.NoEncryption())
    tmp = paths.key.with_name(paths.key.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)           # O_CREAT's mode is masked by umask; fchmod is not
        os.write(fd, pem)
    finally:
        os.close(fd)
    os.replace(tmp, paths.key)
    paths.cert.write_bytes(cert.public_bytes(serialization.Encoding.DER))
    return paths


def certificate_uri(path: Path | str) -> str | None:
    """The application URI in a DER or PEM certificate's SAN (None if it has none)."""
    data = Path(path).read_bytes()
    cert = (x509.load_pem_x509_certificate(data) if data.lstrip().startswith(b"-----")
            else x509.load_der_x509_certificate(data))
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return None
    uris = san.get_values_for_type(x509.UniformResourceIdentifier)
    return uris[0] if uris else None


def fingerprint(path: Path | str) -> str:
    """SHA-256 fingerprint of a certificate (for logs and pins: public, never the key)."""
    data = Path(path).read_bytes()
    cert = (x509.load_pem_x509_certificate(data) if data.lstrip().startswith(b"-----")
            else x509.load_der_x509_certificate(data))
    return cert.fingerprint(hashes.SHA256()).hex(":")


# ------------------------------------------------------------------- `glyco-guard opcua cert`
def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, type=Path, help="folder for NAME_cert.der and NAME_key.pem")
    parser.add_argument("--name", required=True, help="application name (file names and CN)")
    parser.add_argument("--uri", default=None,
                        help="application URI for the SubjectAltName (default urn:glyco_guard:HOST:NAME); "
                             "the client or server must announce the same URI")
    parser.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    parser.add_argument("--host", action="append", default=None, metavar="DNS",
                        help="host name for the SAN (repeatable; default localhost and this host)")
    parser.add_argument("--force", action="store_true", help="replace existing files")


def run(args) -> int:
    import sys
    hosts = tuple(args.host) if args.host else ("localhost", socket.gethostname())
    uri = args.uri or default_uri(args.name)
    try:
        paths = write_certificate(args.out, args.name, uri, args.days, hosts, overwrite=args.force)
    except (CertError, OSError) as exc:
        print(f"glyco-guard opcua cert: {exc}", file=sys.stderr)
        return 2
    print(f"certificate {paths.cert} (DER, URI {uri}, SHA-256 {fingerprint(paths.cert)})")
    print(f"private key {paths.key} (PEM, mode 0600: copy it to the application's host only)")
    return 0
