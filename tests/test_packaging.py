"""An installed (non-editable) wheel carries the bundled model, the dashboard and the phone client."""

import os
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_wheel_finds_its_bundled_files_when_installed(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path / "wheel"),
            str(REPO),
        ],
        check=True,
        capture_output=True,
    )
    wheel = next((tmp_path / "wheel").glob("vantage-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "server/pipeline/aesthetics/models/aesthetic.onnx" in names
    assert "android_client/index.html" in names and "android_client/manifest.webmanifest" in names
    assert "server/app/templates/dashboard.html" in names
    target = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(target)  # what pip puts in site-packages, without touching this venv
    code = (
        "import server.pipeline.aesthetics.resources as r, server.app.dashboard as d, pathlib, sys;"
        "p = r.bundled_path('aesthetic.onnx'); assert str(p).startswith(sys.argv[1]), p;"
        "c = pathlib.Path(d.__file__).resolve().parents[2] / 'android_client';"
        "assert (c / 'index.html').is_file(), c; print(p)"
    )
    env = {**os.environ, "PYTHONPATH": str(target)}
    out = subprocess.run(
        [sys.executable, "-c", code, str(target)], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("aesthetic.onnx")
