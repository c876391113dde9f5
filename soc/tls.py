"""TLS for the console: the server's SSL context, and a self-signed certificate made on first start.

``[web] tls_cert`` / ``tls_key`` (PEM files) turn TLS on; with ``tls_self_signed
= true`` and the two files absent, :func:`ensure_self_signed` writes them
first: an EC P-256 key (mode 0600) and a certificate valid for ten years for
``localhost``, ``127.0.0.1``, ``::1`` and the configured host, which the
operator's browser then has to be told to trust once (its SHA-256
fingerprint is printed at start-up, to compare with the browser's). The
context accepts TLS 1.2 and newer only (Python's defaults for a server
otherwise).
"""
from __future__ import annotations

import datetime
import ipaddress
import os
import ssl
from pathlib import Path

VALID_DAYS = 3650


def ensure_self_signed(cert: Path, key: Path, host: str) -> bool:
    """Write a self-signed certificate and its key unless both exist; True if written."""
    if cert.exists() and key.exists():
        return False
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    pkey = ec.generate_private_key(ec.SECP256R1())
    names: list[x509.GeneralName] = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                                     x509.IPAddress(ipaddress.ip_address("::1"))]
    try:
        ip = ipaddress.ip_address(host)
        if not ip.is_unspecified and x509.IPAddress(ip) not in names:
            names.append(x509.IPAddress(ip))
    except ValueError:
        if host and host != "localhost":
            names.append(x509.DNSName(host))
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "SAFE-TAXI SOC console")])
    now = datetime.datetime.now(datetime.timezone.utc)
    certificate = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
                   .public_key(pkey.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(minutes=5))
                   .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
                   .add_extension(x509.SubjectAlternativeName(names), critical=False)
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                   .sign(pkey, hashes.SHA256()))
    key.parent.mkdir(parents=True, exist_ok=True)
    cert.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pkey.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                   serialization.NoEncryption()))
    cert.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
    return True


def fingerprint(cert: Path) -> str:
    """The certificate's SHA-256 fingerprint, as browsers show it (AA:BB:...)."""
    import hashlib

    der = ssl.PEM_cert_to_DER_cert(cert.read_text())
    return ":".join(f"{b:02X}" for b in hashlib.sha256(der).digest())


def server_context(cert: Path, key: Path) -> ssl.SSLContext:
    """The console's SSL context; ``ssl.SSLError`` / ``OSError`` for unusable files."""
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(str(cert), str(key))
    return ctx


__all__ = ["ensure_self_signed", "server_context", "fingerprint", "VALID_DAYS"]
