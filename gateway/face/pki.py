"""The face's PKI directory: its own certificate (made on first start), trusted and rejected
client certificates.

Layout under ``face.opcua.pki_directory``::

    own/cert.der   the server certificate (self-signed, ApplicationUri in subjectAltName)
    own/key.pem    its RSA private key, mode 0600
    trusted/       client certificates (DER or PEM) allowed to connect
    rejected/      certificates of refused clients, saved for an engineer to review

Every directory is created 0700 and every file written 0600. An existing key readable by group
or others is refused: the face will not serve with a key that may have leaked.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import socket
import stat
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from gateway.errors import GatewayError


class PkiError(GatewayError):
    """The PKI directory cannot be used safely."""


@dataclass(frozen=True)
class Pki:
    """Paths of one PKI directory."""

    root: Path

    @property
    def own(self) -> Path:
        """Directory of the server's certificate and key."""
        return self.root / "own"

    @property
    def cert(self) -> Path:
        """The server certificate (DER)."""
        return self.own / "cert.der"

    @property
    def key(self) -> Path:
        """The server private key (PEM, 0600)."""
        return self.own / "key.pem"

    @property
    def trusted(self) -> Path:
        """Trusted client certificates."""
        return self.root / "trusted"

    @property
    def rejected(self) -> Path:
        """Certificates of refused clients."""
        return self.root / "rejected"


def private_dir(path: Path) -> None:
    """Make ``path`` (and parents) if needed and make sure only its owner can use it (0700)."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        os.chmod(path, 0o700)


def write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to a new file created 0600 (atomically replacing any old one)."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def make_certificate(
    common_name: str,
    application_uri: str,
    *,
    hostnames: tuple[str, ...] = (),
    addresses: tuple[str, ...] = (),
    days: int = 3650,
    key_bits: int = 2048,
    server: bool = True,
) -> tuple[bytes, bytes]:
    """A self-signed OPC UA application certificate: ``(cert DER, key PEM)``.

    The subjectAltName carries ``application_uri`` (OPC UA Part 6), the host names and the
    IP addresses; key usage is what the SignAndEncrypt policies need.
    """
    key = rsa.generate_private_key(public_exponent=65537, key_size=key_bits)
    name = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "reclaimer-gateway"),
        ]
    )
    alt: list[x509.GeneralName] = [x509.UniformResourceIdentifier(application_uri)]
    alt += [x509.DNSName(h) for h in hostnames]
    alt += [x509.IPAddress(ipaddress.ip_address(a)) for a in addresses]
    now = datetime.datetime.now(datetime.UTC)
    usage = [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=True,
                key_encipherment=True,
                data_encipherment=True,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    key_pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    return cert.public_bytes(serialization.Encoding.DER), key_pem


def ensure_pki(
    root: Path, application_uri: str, bind_address: str, *, days: int, key_bits: int
) -> tuple[Pki, bool]:
    """Create the PKI layout and, on first start, the server certificate and key.

    Returns ``(pki, created)``.

    Raises:
        PkiError: a directory cannot be created, or an existing key is readable by others.
    """
    pki = Pki(root)
    try:
        for d in (pki.root, pki.own, pki.trusted, pki.rejected):
            private_dir(d)
        if pki.key.exists():
            mode = stat.S_IMODE(pki.key.stat().st_mode)
            if mode & 0o077:
                raise PkiError(
                    f"{pki.key}: private key has mode {mode:04o}; it must be 0600 "
                    "(chmod 600 it, or delete own/ to make a new certificate)"
                )
            if not pki.cert.exists():
                raise PkiError(f"{pki.cert}: missing beside {pki.key}")
            return pki, False
        host = socket.gethostname()
        addresses = ("127.0.0.1",) if bind_address in ("0.0.0.0", "::") else (bind_address,)
        cert, key = make_certificate(
            f"reclaimer-gateway face@{host}",
            application_uri,
            hostnames=(host, "localhost"),
            addresses=addresses,
            days=days,
            key_bits=key_bits,
        )
        write_private(pki.key, key)
        write_private(pki.cert, cert)
    except OSError as e:
        raise PkiError(f"PKI directory {root}: {e.strerror or e}") from e
    return pki, True


def load_certificate(data: bytes) -> x509.Certificate:
    """A certificate from DER or PEM bytes. Raises ValueError if it is neither."""
    if data.lstrip().startswith(b"-----BEGIN"):
        return x509.load_pem_x509_certificate(data)
    return x509.load_der_x509_certificate(data)


def trusted_certificates(pki: Pki) -> dict[bytes, x509.Certificate]:
    """The trusted client certificates, by SHA-256 fingerprint (unreadable files skipped)."""
    out: dict[bytes, x509.Certificate] = {}
    for path in sorted(pki.trusted.iterdir()):
        if not path.is_file():
            continue
        try:
            cert = load_certificate(path.read_bytes())
        except (OSError, ValueError):
            continue
        out[cert.fingerprint(hashes.SHA256())] = cert
    return out
