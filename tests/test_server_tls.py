"""The local CA and server certificate: constraints a phone accepts, reuse, and re-issue when names change."""

from __future__ import annotations

import os
import ssl

from cryptography import x509

from server.app.tls import ensure_certificates, server_context, server_names


def test_ca_and_server_certificate(tmp_path):
    files = ensure_certificates(tmp_path / "tls", ["localhost", "127.0.0.1", "192.168.0.7"])
    ca = x509.load_pem_x509_certificate(files.ca_cert.read_bytes())
    cert = x509.load_pem_x509_certificate(files.cert.read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign is True
    assert cert.issuer == ca.subject
    cert.verify_directly_issued_by(ca)
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1", "192.168.0.7"]
    assert (cert.not_valid_after_utc - cert.not_valid_before_utc).days <= 398
    usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert x509.oid.ExtendedKeyUsageOID.SERVER_AUTH in usage
    assert os.stat(files.key).st_mode & 0o077 == 0 and os.stat(tmp_path / "tls" / "ca.key").st_mode & 0o077 == 0
    assert isinstance(server_context(files), ssl.SSLContext)


def test_certificates_are_reused_and_reissued_when_names_change(tmp_path):
    first = ensure_certificates(tmp_path, ["localhost", "127.0.0.1"])
    ca_bytes, cert_bytes = first.ca_cert.read_bytes(), first.cert.read_bytes()
    again = ensure_certificates(tmp_path, ["localhost", "127.0.0.1"])
    assert again.cert.read_bytes() == cert_bytes and again.ca_cert.read_bytes() == ca_bytes
    moved = ensure_certificates(tmp_path, ["localhost", "127.0.0.1", "10.1.2.4"])  # a new LAN address
    assert moved.ca_cert.read_bytes() == ca_bytes  # the phone keeps trusting the same CA
    assert moved.cert.read_bytes() != cert_bytes
    san = (
        x509.load_pem_x509_certificate(moved.cert.read_bytes())
        .extensions.get_extension_for_class(x509.SubjectAlternativeName)
        .value
    )
    assert "10.1.2.4" in [str(a) for a in san.get_values_for_type(x509.IPAddress)]


def test_default_names_cover_loopback():
    names = server_names()
    assert {"localhost", "127.0.0.1", "::1"} <= set(names) and "0.0.0.0" not in names


def test_ca_name_constraints_cover_private_networks_only(tmp_path):
    """The CA may vouch only for private addresses, localhost and .local: a public name is left out of the server
    certificate (a client would reject it), and a client checking the constraints accepts the loopback server."""
    from server.app.tls import PERMITTED_NETWORKS

    files = ensure_certificates(
        tmp_path, ["localhost", "127.0.0.1", "vantage.local", "192.168.1.20", "8.8.8.8", "example.com"]
    )
    ca = x509.load_pem_x509_certificate(files.ca_cert.read_bytes())
    ext = ca.extensions.get_extension_for_class(x509.NameConstraints)
    assert ext.critical
    permitted = ext.value.permitted_subtrees
    assert {"localhost", "local"} <= {g.value for g in permitted if isinstance(g, x509.DNSName)}
    assert {str(g.value) for g in permitted if isinstance(g, x509.IPAddress)} == set(PERMITTED_NETWORKS)
    san = (
        x509.load_pem_x509_certificate(files.cert.read_bytes())
        .extensions.get_extension_for_class(x509.SubjectAlternativeName)
        .value
    )
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "vantage.local"}
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1", "192.168.1.20"]
    # OpenSSL enforces the constraints when it verifies the chain: a real handshake on loopback succeeds
    import socket
    import threading

    server_ctx = server_context(files)
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def accept():
        conn, _ = listener.accept()
        try:
            with server_ctx.wrap_socket(conn, server_side=True) as tls:
                tls.recv(1)
        except (OSError, ssl.SSLError):
            pass

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    client_ctx = ssl.create_default_context(cafile=str(files.ca_cert))
    with socket.create_connection(("127.0.0.1", port), timeout=10) as raw:
        with client_ctx.wrap_socket(raw, server_hostname="127.0.0.1") as tls:
            assert tls.version() in ("TLSv1.2", "TLSv1.3")
            tls.sendall(b"x")
    t.join(5)
    listener.close()
