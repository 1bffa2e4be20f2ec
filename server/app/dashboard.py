"""The desktop dashboard at ``/``, the phone client's static files at ``/client/``, and the CA at ``/ca.crt``."""

from __future__ import annotations

import mimetypes
from pathlib import Path

from flask import Blueprint, current_app, redirect, render_template, send_file, send_from_directory

from server.app.errors import ApiError

bp = Blueprint("dashboard", __name__)

mimetypes.add_type("text/javascript", ".js")
mimetypes.add_type("text/javascript", ".mjs")
mimetypes.add_type("application/manifest+json", ".webmanifest")


def client_dir() -> Path | None:
    """android_client/ from the config, the checkout (beside server/), or the installed package data."""
    configured = current_app.config.get("CLIENT_DIR")
    candidates = [Path(configured)] if configured else []
    here = Path(__file__).resolve()
    candidates += [here.parents[2] / "android_client", here.parent / "android_client"]
    for path in candidates:
        if path.is_dir():
            return path
    return None


@bp.get("/")
def index():
    return render_template("dashboard.html")


@bp.get("/client")
def client_root():
    return redirect("/client/", code=308)


@bp.get("/client/")
@bp.get("/client/<path:name>")
def client(name: str = "index.html"):
    folder = client_dir()
    if folder is None:
        raise ApiError(404, "the phone client (android_client/) is not part of this installation")
    # send_from_directory joins safely: a name that leaves the folder is a 404
    response = send_from_directory(folder, name, max_age=0)
    if name.endswith("sw.js"):
        response.headers["Service-Worker-Allowed"] = "/client/"
    return response


@bp.get("/ca.crt")
def ca_certificate():
    path = current_app.config.get("CA_CERT")
    if not path or not Path(path).is_file():
        raise ApiError(404, "this server runs without its own certificate authority (plain HTTP)")
    return send_file(path, mimetype="application/x-x509-ca-cert", as_attachment=True, download_name="vantage-ca.crt")
