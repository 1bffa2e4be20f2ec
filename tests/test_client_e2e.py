"""Runs the phone client's JavaScript tests (node --test) under pytest, so `make test` covers them.

- the unit tests of the client's pure modules (pose packing, upload queue, instruction rendering, support checks);
- the dashboard's video upload in headless Chromium against a real `vantage serve --http` (dashboard.test.mjs);
- the end-to-end test: headless Chromium (playwright-core) with iwer as the synthetic XR device against a real
  `vantage serve --http` on 127.0.0.1 (tests/client/e2e.test.mjs; screenshots under out/client-e2e/).

`make client-setup` (run by `make test` and so by .ci/run) installs Chromium (Debian) and the npm packages.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLIENT_TESTS = ROOT / "tests" / "client"
BROWSER_TESTS = (
    "e2e.test.mjs",
    "dashboard.test.mjs",
    "subject.test.mjs",
)  # need Chromium and a server: run on their own below
UNIT_TESTS = sorted(p for p in CLIENT_TESTS.glob("*.test.mjs") if p.name not in BROWSER_TESTS)
CHROMIUM = os.environ.get("CHROMIUM_PATH", "/usr/bin/chromium")
NODE = shutil.which("node")


def _run_node(files, timeout):
    env = dict(os.environ, VANTAGE_PYTHON=sys.executable)
    proc = subprocess.run(
        [NODE, "--test", "--test-reporter=spec", *map(str, files)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    out = proc.stdout + proc.stderr
    print(out[-20000:])
    return proc.returncode, out


@pytest.mark.skipif(NODE is None, reason="node is not installed (make client-setup needs nodejs)")
def test_client_unit_tests_pass():
    assert UNIT_TESTS, "no client unit tests found"
    rc, out = _run_node(UNIT_TESTS, timeout=120)
    assert rc == 0, f"node --test failed:\n{out[-6000:]}"
    assert "# fail 0" in out or "ℹ fail 0" in out


def _e2e_missing() -> str | None:
    if NODE is None:
        return "node is not installed (make client-setup)"
    if not Path(CHROMIUM).exists():
        return f"Chromium is not installed at {CHROMIUM} (make client-setup: apt-get install chromium)"
    for pkg in ("playwright-core", "iwer"):
        if not (ROOT / "node_modules" / pkg / "package.json").exists():
            return f"the npm package {pkg} is not installed (make client-setup: npm ci)"
    return None


@pytest.mark.skipif(_e2e_missing() is not None, reason=str(_e2e_missing()))
def test_client_end_to_end_in_headless_chromium():
    rc, out = _run_node([CLIENT_TESTS / "e2e.test.mjs"], timeout=20 * 60)
    assert rc == 0, f"the end-to-end test failed:\n{out[-8000:]}"
    assert "fail 0" in out and "pass 4" in out


@pytest.mark.skipif(_e2e_missing() is not None, reason=str(_e2e_missing()))
def test_dashboard_uploads_a_video_in_headless_chromium():
    rc, out = _run_node([CLIENT_TESTS / "dashboard.test.mjs"], timeout=5 * 60)
    assert rc == 0, f"the dashboard test failed:\n{out[-8000:]}"
    assert "fail 0" in out and "pass 1" in out


@pytest.mark.skipif(_e2e_missing() is not None, reason=str(_e2e_missing()))
def test_marking_the_subject_reaches_the_server_in_headless_chromium():
    rc, out = _run_node([CLIENT_TESTS / "subject.test.mjs"], timeout=5 * 60)
    assert rc == 0, f"the subject-marking test failed:\n{out[-8000:]}"
    assert "fail 0" in out and "pass 1" in out
