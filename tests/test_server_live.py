"""The real server: `vantage serve` as a subprocess on 127.0.0.1 over HTTPS, checked with the CA it generated;
persistence across a restart; 8 concurrent clients x 40 uploads (over HTTPS too) lose nothing."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import ssl
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import requests
from cryptography import x509

from server.app.simphone import jpeg_bytes, noise_image

REPO = Path(__file__).resolve().parents[1]


class Served:
    """A `vantage serve` child process; stops it on exit."""

    def __init__(self, data: Path, *extra: str):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server",
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--data",
                str(data),
                *extra,
            ],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self.base = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.lines.append(line)
            m = re.search(r"listening on (https?://127\.0\.0\.1:\d+)", line)
            if m:
                self.base = m.group(1)
            if self.base and (
                "--http" not in extra
                and "ca.crt" in line  # HTTPS: the CA line comes last
                or "--http" in extra
                and ("/client/?session=" in line or "--no-session" in extra and line.startswith("Dashboard"))
            ):
                break
        if self.base is None:
            self.stop()
            raise AssertionError("vantage serve did not start:\n" + "".join(self.lines))
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self):
        for line in self.proc.stdout:
            self.lines.append(line)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


def test_https_serve_with_generated_ca_and_restart(tmp_path):
    data = tmp_path / "data"
    served = Served(data)
    try:
        ca = data / "tls" / "ca.crt"
        assert served.base.startswith("https://127.0.0.1:")
        text = "".join(served.lines)
        assert "Pair a phone" in text and "/client/?session=" in text
        # the dashboard and the pairing link name the same host (one origin, one certificate name)
        dashboard = next(line for line in served.lines if line.startswith("Dashboard: "))
        pairing = next(line.strip() for line in served.lines if "/client/?session=" in line)
        assert dashboard.split()[1].split("/")[2] == pairing.split("/")[2] == served.base.split("/")[2]
        assert "on this computer also https://localhost:" in text
        assert "█" in text or "▀" in text  # the terminal QR code
        # the server certificate verifies against the generated CA, for 127.0.0.1 and localhost
        session = requests.Session()
        session.trust_env = False  # else REQUESTS_CA_BUNDLE overrides session.verify
        session.verify = str(ca)
        assert session.get(served.base + "/api/v1/health", timeout=10).json()["ok"] is True
        port = served.base.rsplit(":", 1)[1]
        assert session.get(f"https://localhost:{port}/api/v1/health", timeout=10).status_code == 200
        # ... and not without it
        with pytest.raises(requests.exceptions.SSLError):
            requests.get(served.base + "/api/v1/health", timeout=10, verify=True)
        assert session.get(served.base + "/ca.crt", timeout=10).content == ca.read_bytes()
        cert = x509.load_pem_x509_certificate(ssl.get_server_certificate(("127.0.0.1", int(port))).encode())
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in names.get_values_for_type(x509.DNSName)
        assert "127.0.0.1" in [str(a) for a in names.get_values_for_type(x509.IPAddress)]

        created = session.post(served.base + "/api/v1/sessions", json={"n_views": 4}, timeout=10)
        assert created.status_code == 201
        s = created.json()
        assert s["pair_url"].startswith(served.base + "/client/?session=")  # what the phone must reach
        auth = {"Authorization": f"Bearer {s['token']}"}
        image = jpeg_bytes(noise_image(64, 48, seed=1))
        meta = {
            "world_from_cam": s["plan"]["cells"][0]["ar_world_from_cam"],
            "width": 64,
            "height": 48,
            "K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]],
            "idempotency_key": "a",
        }
        r = session.post(
            f"{served.base}/api/v1/sessions/{s['id']}/views",
            headers=auth,
            timeout=10,
            files={"image": ("a.jpg", image, "image/jpeg")},
            data={"meta": json.dumps(meta)},
        )
        assert r.status_code == 201, r.text
        g = session.post(
            f"{served.base}/api/v1/sessions/{s['id']}/guidance",
            headers=auth,
            timeout=10,
            json={"world_from_cam": meta["world_from_cam"]},
        )
        assert g.status_code == 200 and g.json()["target"] == 1
        page = session.get(served.base + "/", timeout=10)
        assert page.status_code == 200 and "Vantage" in page.text
        assert session.get(served.base + "/client/", timeout=10).status_code == 200
        # a job interrupted by the restart: leave one running (the real pipeline) when the server stops
        job = session.post(f"{served.base}/api/v1/sessions/{s['id']}/recommendation", headers=auth, timeout=10)
        assert job.status_code == 202
        assert served.stop() == 0
        assert "stopped" in "".join(served.lines)

        again = Served(data)  # same data dir: same CA, same sessions, same views
        try:
            session.verify = str(ca)
            state = session.get(f"{again.base}/api/v1/sessions/{s['id']}", headers=auth, timeout=10)
            assert state.status_code == 200
            doc = state.json()
            assert doc["view_count"] == 1 and doc["coverage"]["done"] == [0]
            img = session.get(again.base + doc["views"][0]["image_url"], headers=auth, timeout=10)
            assert img.content == image
            assert doc["job"]["state"] in ("failed", "done")  # a fast machine may have finished it
            if doc["job"]["state"] == "failed":
                assert doc["job"]["error"] in ("interrupted by a server restart",) or "pipeline" in doc["job"]["error"]
        finally:
            again.stop()
    finally:
        served.stop()


def test_eight_concurrent_clients_upload_forty_views_each_and_lose_nothing(tmp_path):
    served = Served(tmp_path / "data", "--no-session", "--threads", "8", "--max-views", "400")  # HTTPS, its CA
    ca = str(tmp_path / "data" / "tls" / "ca.crt")
    try:
        base = served.base
        created = requests.post(base + "/api/v1/sessions", json={"n_views": 4}, timeout=10, verify=ca).json()
        auth = {"Authorization": f"Bearer {created['token']}"}
        pose = created["plan"]["cells"][0]["ar_world_from_cam"]
        sent: dict[str, str] = {}
        errors: list[str] = []
        lock = threading.Lock()

        def phone(p: int) -> None:
            http = requests.Session()
            http.trust_env, http.verify = False, ca
            for i in range(40):
                image = jpeg_bytes(noise_image(32, 24, seed=1000 * p + i))
                key = f"phone{p}-view{i}"
                meta = {
                    "world_from_cam": pose,
                    "width": 32,
                    "height": 24,
                    "K": [[30, 0, 16], [0, 30, 12], [0, 0, 1]],
                    "idempotency_key": key,
                }
                for attempt in range(2 if i % 10 == 0 else 1):  # some retries, as a flaky phone would
                    r = http.post(
                        f"{base}/api/v1/sessions/{created['id']}/views",
                        headers=auth,
                        timeout=30,
                        files={"image": ("v.jpg", image, "image/jpeg")},
                        data={"meta": json.dumps(meta)},
                    )
                    if r.status_code not in (200, 201) or r.json()["duplicate"] != (attempt == 1):
                        with lock:
                            errors.append(f"{key}: {r.status_code} {r.text[:100]}")
                        return
                with lock:
                    sent[r.json()["id"]] = hashlib.sha256(image).hexdigest()

        threads = [threading.Thread(target=phone, args=(p,)) for p in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert errors == []
        state = requests.get(f"{base}/api/v1/sessions/{created['id']}", headers=auth, timeout=10, verify=ca).json()
        assert state["view_count"] == 320 == len(sent)
        assert {v["id"]: v["sha256"] for v in state["views"]} == sent
        assert sorted(v["seq"] for v in state["views"]) == list(range(320))
        for v in state["views"][::37]:  # the stored bytes are the uploaded bytes
            body = requests.get(base + v["image_url"], headers=auth, timeout=10, verify=ca).content
            assert hashlib.sha256(body).hexdigest() == sent[v["id"]]
    finally:
        served.stop()


def test_plain_http_mode(tmp_path):
    served = Served(tmp_path / "data", "--http")
    try:
        assert served.base.startswith("http://127.0.0.1:")
        text = "".join(served.lines)
        assert "/ca.crt" not in text and f"{served.base}/client/?session=" in text
        assert requests.get(served.base + "/api/v1/health", timeout=10).json()["ok"] is True
        r = requests.get(served.base + "/ca.crt", timeout=10)
        assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
        assert not (tmp_path / "data" / "tls").exists()
    finally:
        served.stop()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--port", "70000"], "--port"),
        (["--threads", "0"], "--threads"),
        (["--aesthetic-model", "/nonexistent.onnx"], "does not exist"),
    ],
)
def test_bad_arguments_are_one_line_errors(tmp_path, args, message):
    proc = subprocess.run(
        [sys.executable, "-m", "server", "serve", "--http", "--data", str(tmp_path), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
