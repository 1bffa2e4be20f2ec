"""`vantage serve`: the web server for the phone client and the dashboard (waitress; HTTPS with a local CA)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from server.errors import VantageError

HELP = "run the web server for the phone client and the dashboard"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--host",
        default=None,
        help="address to listen on (default 0.0.0.0 so a phone on the LAN can reach it; 127.0.0.1 with --http)",
    )
    parser.add_argument("--port", type=int, default=8443, help="port (default 8443; 0 picks a free one)")
    parser.add_argument(
        "--data",
        default=None,
        metavar="DIR",
        help="data folder for sessions, uploads, results and certificates "
        "(default $VANTAGE_DATA or ~/.local/share/vantage)",
    )
    parser.add_argument(
        "--http",
        action="store_true",
        help="plain HTTP (for localhost, or a phone on USB with `adb reverse tcp:PORT tcp:PORT`)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=4,
        help="request threads (default 4: on a few cores more threads only queue on the GIL)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="recommendation jobs run at once on this machine (default 1; not with --queue)",
    )
    parser.add_argument(
        "--queue",
        default=None,
        metavar="URL",
        help="send recommendation jobs to `vantage worker`s through this Redis "
        "(redis://[:PASSWORD@]HOST:6379/0) instead of running them here",
    )
    parser.add_argument("--max-views", type=int, default=200, help="views per session (default 200)")
    parser.add_argument("--max-image-mb", type=float, default=25, help="bytes per uploaded image, in MB (default 25)")
    parser.add_argument(
        "--max-video-mb",
        type=float,
        default=300,
        help="bytes of a session's uploaded video (PUT .../video), in MB (default 300)",
    )
    parser.add_argument(
        "--aesthetic-model",
        default=None,
        metavar="ONNX",
        help="plug-in aesthetic model for recommendation jobs (default: the bundled one)",
    )
    parser.add_argument(
        "--public-url", default=None, help="base URL the phone uses (default: this machine's LAN address and the port)"
    )
    parser.add_argument("--no-session", action="store_true", help="do not create a session at start")
    limits = parser.add_argument_group('limits for clients (docs/server.md, "Limits")')
    limits.add_argument(
        "--session-ttl",
        type=float,
        default=7 * 86400,
        metavar="SECONDS",
        help="delete a session unused for this long (default 604800: 7 days)",
    )
    limits.add_argument(
        "--quota-gb",
        type=float,
        default=None,
        help="most the data folder may hold, in GB (default: no cap; the disk always keeps 10%% free)",
    )
    limits.add_argument(
        "--min-free-percent",
        type=float,
        default=10.0,
        help="never fill the data folder's disk beyond this share of free space (default 10)",
    )
    limits.add_argument(
        "--sessions-per-minute", type=float, default=30, help="new sessions a minute per client address (default 30)"
    )
    limits.add_argument(
        "--max-queued-jobs",
        type=int,
        default=16,
        help="recommendation jobs waiting at once, all sessions together (default 16)",
    )
    limits.add_argument(
        "--max-client-connections", type=int, default=32, help="open connections per client address (default 32)"
    )
    limits.add_argument(
        "--header-timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="time a request head may take to arrive (default 10)",
    )
    parser.add_argument(
        "--group",
        default=None,
        help="let this group read the data folder (umask 027, folder 2750); default: private to "
        "this user (umask 077, folder 0700, files 0600)",
    )
    from server.commands.recommend import add_resource_arguments

    add_resource_arguments(parser, workers=True)


def resource_options(args) -> dict:
    """Each job's memory budget (the safe share divided among the workers unless --memory-gb says), cache cap and
    MPI size, as run_recommendation options; validated here so a bad value fails at start, not in every job."""
    from server.pipeline.budget import MemoryBudget
    from server.pipeline.cache import max_cache_bytes

    budget = MemoryBudget.from_gb(args.memory_gb, workers=args.workers)
    max_cache_bytes(args.cache_max_gb)
    if args.mpi_size is not None and args.mpi_size < 0:
        raise VantageError(f"--mpi-size must be 0 (full resolution) or a number of pixels, got {args.mpi_size}")
    options = {"memory_gb": round(budget.gb, 3)}
    if args.cache_max_gb is not None:
        options["cache_max_gb"] = args.cache_max_gb
    if args.mpi_size is not None:
        options["mpi_size"] = args.mpi_size
    return options


def _qr_text(url: str) -> str:
    import io

    import qrcode

    qr = qrcode.QRCode(border=1)
    qr.add_data(url)
    qr.make(fit=True)
    out = io.StringIO()
    qr.print_ascii(out=out, invert=True)
    return out.getvalue()


def run(args) -> int:
    from server.app import create_app, default_data_dir
    from server.app import httpserver, storage, tls

    if not 0 <= args.port <= 65535:
        raise VantageError(f"--port must be 0..65535, got {args.port}")
    if args.threads < 1 or args.workers < 1:
        raise VantageError("--threads and --workers must be at least 1")
    host = args.host or ("127.0.0.1" if args.http else "0.0.0.0")
    data = Path(args.data or default_data_dir()).expanduser().resolve()
    try:
        data.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise VantageError(f"cannot create the data folder {data}: {exc.strerror}") from None
    scheme = "http" if args.http else "https"
    lan = tls.lan_addresses()
    phone_host = host if host not in ("0.0.0.0", "::") else (lan[0] if lan else "127.0.0.1")
    if args.max_views < 1 or not args.max_image_mb > 0 or not args.max_video_mb > 0:
        raise VantageError("--max-views must be at least 1, and --max-image-mb and --max-video-mb positive")
    if (
        not args.session_ttl > 0
        or (args.quota_gb is not None and not args.quota_gb > 0)
        or not args.sessions_per_minute > 0
        or args.max_queued_jobs < 1
        or args.max_client_connections < 1
        or not args.header_timeout > 0
        or not 0 <= args.min_free_percent < 100
    ):
        raise VantageError(
            "--session-ttl, --quota-gb, --sessions-per-minute, --max-queued-jobs, "
            "--max-client-connections and --header-timeout must be positive"
        )
    try:
        storage.secure_data_dir(data, args.group)
    except (ValueError, OSError) as exc:
        raise VantageError(f"cannot set the data folder's permissions: {exc}") from None
    config = {
        "DATA_DIR": data,
        "JOB_WORKERS": args.workers,
        "MAX_VIEWS": args.max_views,
        "MAX_IMAGE_BYTES": int(args.max_image_mb * 1024 * 1024),
        "MAX_VIDEO_BYTES": int(args.max_video_mb * 1024 * 1024),
        "SESSION_TTL_S": args.session_ttl,
        "QUOTA_GB": args.quota_gb,
        "SESSIONS_PER_MINUTE": args.sessions_per_minute,
        "MAX_QUEUED_JOBS": args.max_queued_jobs,
        "MIN_FREE_FRACTION": args.min_free_percent / 100,
    }
    limits = httpserver.FrontLimits(
        header_timeout_s=args.header_timeout,
        per_client=args.max_client_connections,
        max_upload_bytes=int(args.max_image_mb * 1024 * 1024) + 1024 * 1024,
        max_video_bytes=int(args.max_video_mb * 1024 * 1024),
    )
    if args.queue:
        from server.app.taskqueue import check_url

        config["QUEUE_URL"] = check_url(args.queue)
    config["RECOMMEND_OPTIONS"] = {"show_progress": False, **resource_options(args)}
    if args.aesthetic_model:
        model = Path(args.aesthetic_model).expanduser().resolve()
        if not model.is_file():
            raise VantageError(f"--aesthetic-model {model} does not exist")
        config["RECOMMEND_OPTIONS"]["aesthetic_model"] = str(model)
    files = None
    if not args.http:
        names = tls.server_names([host] if host not in ("0.0.0.0", "::") else [])
        files = tls.ensure_certificates(data / "tls", names)
        config["CA_CERT"] = str(files.ca_cert)
    app = create_app(config)

    def ready(port: int) -> None:
        base = args.public_url.rstrip("/") if args.public_url else f"{scheme}://{_url_host(phone_host)}:{port}"
        app.config["PUBLIC_URL"] = base
        local = f"{scheme}://{'localhost' if host in ('0.0.0.0', '::', '127.0.0.1') else _url_host(host)}:{port}"
        print(f"Vantage server listening on {scheme}://{_url_host(host)}:{port} (data in {data})", flush=True)
        if not args.no_session:
            created = app.test_client().post("/api/v1/sessions", json={})
            if created.status_code == 201:
                doc = created.get_json()
                # the dashboard on the pairing link's host: one origin, one certificate name, for both
                fragment = f"#session={doc['id']}&token={doc['token']}"
                print(f"Dashboard: {base}/{fragment}")
                if local != base:
                    print(f"  (on this computer also {local}/{fragment})")
                print(f"Pair a phone (scan the code, or open the URL on the phone):\n  {doc['pair_url']}")
                print(_qr_text(doc["pair_url"]))
            else:
                print(f"Dashboard: {base}/  (could not create a session: {created.get_json()})")
        else:
            print(f"Dashboard: {base}/")
        if args.queue:
            from server.app.taskqueue import redact

            down = app.extensions["vantage"].jobs.ready()
            print(
                f"Jobs go to the queue at {redact(args.queue)}: run `vantage worker --queue URL --data DIR` on "
                f"machines that share {data}"
                + (f" (warning: {down}; new jobs get 503 until it is reachable)" if down else ""),
                flush=True,
            )
        if files is not None:
            print(f"First time on a phone? Install the CA certificate from {base}/ca.crt", flush=True)
        sys.stdout.flush()

    try:
        httpserver.serve(
            app, host, args.port, tls_files=files, socket_dir=data, threads=args.threads, on_ready=ready, limits=limits
        )
    except OSError as exc:
        raise VantageError(f"cannot listen on {host}:{args.port}: {exc.strerror or exc}") from None
    finally:
        app.extensions["vantage"].close()
    print("Vantage server stopped", flush=True)
    return 0


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host
