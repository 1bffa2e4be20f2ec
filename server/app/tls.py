"""A local certificate authority and a server certificate for HTTPS on the LAN (the ``cryptography`` package).

The CA is made once and kept in the data dir (a phone installs it from ``/ca.crt``); the server certificate is
re-issued whenever the machine's names or addresses change or it nears expiry. Keys are written mode 0600.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import socket
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

from server.app.storage import atomic_write_bytes

CA_DAYS = 3650
SERVER_DAYS = 397  # browsers reject longer-lived server certificates
# what the local CA may vouch for (X.509 name constraints): a phone that trusts it trusts nothing on the internet,
# and it still covers the server wherever it moves on a private network (so a new network needs no new trust)
PERMITTED_NETWORKS = (
    "10.0.0.0/8",
    "172.16.0.0/12",
    "192.168.0.0/16",
    "127.0.0.0/8",
    "169.254.0.0/16",
    "100.64.0.0/10",
    "::1/128",
    "fc00::/7",
    "fe80::/10",
)
PERMITTED_DOMAINS = ("localhost", "local")  # "local" permits every name under .local (mDNS)


@dataclass
class TlsFiles:
    ca_cert: Path
    cert: Path
    key: Path


def lan_addresses() -> list[str]:
    """IPv4 addresses of this machine's interfaces (loopback excluded), found without sending any packet."""
    found: list[str] = []
    if sys.platform.startswith("linux"):
        import fcntl

        for _, name in socket.if_nameindex():
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                packed = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name[:15].encode()))  # SIOCGIFADDR
                found.append(socket.inet_ntoa(packed[20:24]))
            except OSError:
                pass
            finally:
                s.close()
    try:
        for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET):
            found.append(str(info[4][0]))
    except OSError:
        pass
    out = []
    for a in found:
        if not ipaddress.ip_address(a).is_loopback and a not in out:
            out.append(a)
    return out


def server_names(extra: list[str] | None = None) -> list[str]:
    """DNS names and IP addresses the server certificate must cover."""
    names = ["localhost", "127.0.0.1", "::1", socket.gethostname(), *lan_addresses(), *(extra or [])]
    out = []
    for n in names:
        if n and n not in out and n != "0.0.0.0":
            out.append(n)
    return out


def _general_names(names: list[str]):
    from cryptography import x509

    out: list[x509.GeneralName] = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return out


def permitted_domains() -> list[str]:
    """localhost, .local, and the machine's own single-label host name (what phones on a LAN reach it by)."""
    out = list(PERMITTED_DOMAINS)
    host = socket.gethostname().lower()
    if host and "." not in host and host not in out and all(c.isalnum() or c == "-" for c in host):
        out.append(host)
    return out


def name_constraints():
    from cryptography import x509

    subtrees = [x509.DNSName(d) for d in permitted_domains()]
    subtrees += [x509.IPAddress(ipaddress.ip_network(n)) for n in PERMITTED_NETWORKS]
    return x509.NameConstraints(permitted_subtrees=subtrees, excluded_subtrees=None)


def allowed_by(ca_cert, name: str) -> bool:
    """Whether ``ca_cert``'s name constraints (if any: a CA made before them has none) permit ``name``."""
    from cryptography import x509

    try:
        nc = ca_cert.extensions.get_extension_for_class(x509.NameConstraints).value
    except x509.ExtensionNotFound:
        return True
    permitted = nc.permitted_subtrees or []
    if _is_ip(name):
        ip = ipaddress.ip_address(name)
        return any(
            isinstance(g, x509.IPAddress) and ip in g.value  # type: ignore[operator]  # (networks here)
            for g in permitted
        )
    name = name.lower().rstrip(".")
    return any(isinstance(g, x509.DNSName) and (name == g.value or name.endswith("." + g.value)) for g in permitted)


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization

    data = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    atomic_write_bytes(path, data)
    os.chmod(path, 0o600)


def _load(path: Path):
    from cryptography import x509

    return x509.load_pem_x509_certificate(path.read_bytes())


def ensure_certificates(folder: Path, names: list[str] | None = None) -> TlsFiles:
    """CA (made once) and a server certificate covering ``names`` (default :func:`server_names`) in ``folder``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    files = TlsFiles(folder / "ca.crt", folder / "server.crt", folder / "server.key")
    ca_key_path = folder / "ca.key"
    names = names or server_names()
    now = dt.datetime.now(dt.timezone.utc)

    if files.ca_cert.exists() and ca_key_path.exists():
        ca_cert = _load(files.ca_cert)
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), None)
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name(
            [
                x509.NameAttribute(NameOID.COMMON_NAME, f"Vantage local CA ({socket.gethostname()})"),
                x509.NameAttribute(NameOID.ORGANIZATION_NAME, "Vantage"),
            ]
        )
        ca_cert = (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(subject)
            .public_key(ca_key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    key_cert_sign=True,
                    crl_sign=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
            .add_extension(name_constraints(), critical=True)
            .sign(ca_key, hashes.SHA256())
        )
        _write_key(ca_key_path, ca_key)
        atomic_write_bytes(files.cert.with_name("ca.crt"), ca_cert.public_bytes(serialization.Encoding.PEM))
        for stale in (files.cert, files.key):
            stale.unlink(missing_ok=True)

    outside = [n for n in names if not allowed_by(ca_cert, n)]
    if outside:
        print(
            f"vantage: the local CA covers private addresses, localhost and .local names only; the certificate "
            f"leaves out {', '.join(outside)} (use a private address or NAME.local)",
            file=sys.stderr,
        )
        names = [n for n in names if n not in outside]
    if files.cert.exists() and files.key.exists() and _covers(_load(files.cert), names, ca_cert, now):
        return files
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, names[0])]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=SERVER_DAYS))
        .add_extension(x509.SubjectAlternativeName(_general_names(names)), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)  # type: ignore[arg-type]  # (the CA key is the EC key written here)
        .sign(ca_key, hashes.SHA256())  # type: ignore[arg-type]  # (the CA key is the EC key written here)
    )
    _write_key(files.key, key)
    atomic_write_bytes(files.cert, cert.public_bytes(serialization.Encoding.PEM))
    return files


def _covers(cert, names: list[str], ca_cert, now) -> bool:
    from cryptography import x509

    if cert.issuer != ca_cert.subject or cert.not_valid_after_utc - now < dt.timedelta(days=30):
        return False
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return False
    have = {str(v) for v in san.get_values_for_type(x509.IPAddress)} | set(san.get_values_for_type(x509.DNSName))
    return all(str(ipaddress.ip_address(n)) in have if _is_ip(n) else n in have for n in names)


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return False


def server_context(files: TlsFiles):
    import ssl

    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(files.cert, files.key)
    return ctx
