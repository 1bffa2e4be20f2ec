"""Serving the app on waitress, with HTTPS in front of it.

waitress speaks only plain HTTP, so for HTTPS it listens on a private unix socket (mode 0600, in the data dir) and
an asyncio TLS front end (the standard library's ``ssl``, non-blocking handshakes), in a process of its own,
accepts the network connections and relays bytes both ways. waitress is told the scheme is https, so URLs the app
builds are right.
"""
from __future__ import annotations

import asyncio
import logging
import os
import signal
import ssl
import threading
from pathlib import Path

log = logging.getLogger("vantage.server")


def _quiet_tls_errors(loop, context) -> None:
    """A phone that does not trust the CA yet fails the handshake: one log line, not a traceback."""
    exc = context.get("exception")
    if isinstance(exc, (ssl.SSLError, ConnectionError, TimeoutError)):
        log.info("TLS connection failed: %s", exc)
        return
    loop.default_exception_handler(context)


class TlsFront:
    """TLS listener on (host, port) relaying each connection to a unix socket."""

    def __init__(self, host: str, port: int, context: ssl.SSLContext, upstream: Path):
        self.host, self.port, self.context, self.upstream = host, port, context, str(upstream)
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self._server = None
        self.thread = threading.Thread(target=self._run, name="vantage-tls", daemon=True)

    def start(self) -> int:
        self.thread.start()
        self.ready.wait(30)
        if self.error is not None:
            raise self.error
        return self.port

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.set_exception_handler(_quiet_tls_errors)
        try:
            self._server = self.loop.run_until_complete(asyncio.start_server(
                self._handle, self.host, self.port, ssl=self.context, ssl_handshake_timeout=15, backlog=256))
            self.port = self._server.sockets[0].getsockname()[1]
        except BaseException as exc:  # report a bind failure to the starting thread
            self.error = exc
            self.ready.set()
            return
        self.ready.set()
        self.loop.run_forever()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_unix_connection(self.upstream)
        except OSError:
            writer.close()
            return

        async def pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            try:
                while True:
                    data = await src.read(65536)
                    if not data:
                        break
                    dst.write(data)
                    await dst.drain()
            except (OSError, ssl.SSLError, asyncio.IncompleteReadError):
                pass
            finally:
                try:
                    dst.close()
                except (OSError, RuntimeError):
                    pass

        await asyncio.gather(pump(reader, up_writer), pump(up_reader, writer))

    def stop(self) -> None:
        def _close():
            if self._server is not None:
                self._server.close()
            self.loop.stop()

        if self.loop.is_running():
            self.loop.call_soon_threadsafe(_close)
        self.thread.join(5)


class TlsFrontProcess:
    """The TLS front end in its own process: relaying bytes then never waits on the app's GIL (nor the app on it)."""

    def __init__(self, host: str, port: int, cert: Path, key: Path, upstream: Path):
        import subprocess
        import sys

        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
        self.proc = subprocess.Popen([sys.executable, "-m", "server.app.httpserver", "front", host, str(port),
                                      str(cert), str(key), str(upstream)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env)

    def start(self) -> int:
        line = self.proc.stdout.readline().strip()
        if not line.startswith("port "):
            self.proc.wait(5)
            raise OSError(line or f"the TLS front end exited with code {self.proc.returncode}")
        return int(line.split()[1])

    def stop(self) -> None:
        import subprocess

        try:
            self.proc.stdin.close()  # the front end exits when its stdin closes (also if this process dies)
            self.proc.wait(5)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()


def _front_main(host: str, port: str, cert: str, key: str, upstream: str) -> int:
    import sys
    import threading

    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(cert, key)
    front = TlsFront(host, int(port), ctx, Path(upstream))
    try:
        actual = front.start()
    except OSError as exc:
        print(f"cannot listen on {host}:{port}: {exc.strerror or exc}", flush=True)
        return 1
    print(f"port {actual}", flush=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.stdin.close())
    done = threading.Event()

    def watch():
        try:
            sys.stdin.read()
        except (OSError, ValueError):
            pass
        done.set()

    threading.Thread(target=watch, daemon=True).start()
    try:
        done.wait()
    except KeyboardInterrupt:
        pass
    front.stop()
    return 0


def serve(app, host: str, port: int, *, tls_files=None, socket_dir: Path | None = None,
          threads: int = 4, on_ready=None) -> None:
    """Run until SIGINT / SIGTERM. ``on_ready(port)`` is called once the listening port is known.
    With ``tls_files`` (server.app.tls.TlsFiles) it serves HTTPS through a TLS front-end process."""
    import sys

    from waitress import create_server

    # short GIL slices: a request thread waiting for the GIL behind another one costs latency, not throughput
    sys.setswitchinterval(float(os.environ.get("VANTAGE_SWITCH_INTERVAL", "0.0005")))
    front = None
    if tls_files is None:
        server = create_server(app, host=host, port=port, threads=threads, channel_timeout=60, ident="vantage",
                               connection_limit=200)
        actual = server.effective_port
    else:
        sock = Path(socket_dir) / "waitress.sock"
        sock.unlink(missing_ok=True)
        server = create_server(app, unix_socket=str(sock), unix_socket_perms="600", url_scheme="https",
                               threads=threads, channel_timeout=60, ident="vantage", connection_limit=200)
        front = TlsFrontProcess(host, port, tls_files.cert, tls_files.key, sock)
        try:
            actual = front.start()
        except OSError:
            server.close()
            raise

    def _stop(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        if on_ready is not None:
            on_ready(actual)
        server.run()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        if front is not None:
            front.stop()
        server.close()
        if tls_files is not None:
            try:
                os.unlink(Path(socket_dir) / "waitress.sock")
            except FileNotFoundError:
                pass


if __name__ == "__main__":
    import sys

    if len(sys.argv) == 7 and sys.argv[1] == "front":
        sys.exit(_front_main(*sys.argv[2:]))
    sys.exit("usage: python -m server.app.httpserver front HOST PORT CERT KEY UPSTREAM_SOCKET")
