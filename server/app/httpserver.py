"""Serving the app on waitress, behind a front end that is the only thing facing the network.

waitress listens on a private unix socket (mode 0600, in the data dir). A front end (asyncio, in a process of its
own so that relaying never waits on the app's GIL) accepts the network connections, with TLS (the standard
library's ``ssl``) or, with ``--http``, without, and relays each request to waitress. It reads each request's
head itself, which is what bounds what a stranger can hold (``FrontLimits``):

- a request head must arrive within ``header_timeout_s`` of its first byte (408 otherwise: no slowloris);
- at most ``per_client`` connections per client address (counted from the TCP accept, before TLS); a new one
  first closes that client's connections idling between requests (a school's phones behind one NAT keep
  working), else it is refused with 503; new connections beyond ``connects_per_s`` are closed unanswered;
- a body larger than its route allows is refused with 413 before it is read (``Content-Length``) or as soon as
  it is exceeded (chunked): uploads (multipart with a token) ``max_upload_bytes``, a session's video (``PUT
  /api/v1/sessions/<id>/video`` with a token and a video Content-Type, else a 415 at its head) ``max_video_bytes``,
  all else ``max_body_bytes`` (small bodies are read whole before waitress sees them; a chunked one there is a 411;
  upload bodies are relayed as they come, 64 kB reads, and waitress spools each to a temp file: none is held in
  memory);
- upload bodies flow at ``client_bytes_per_s`` per address (``total_bytes_per_s`` for all) after a burst (TCP
  backpressure slows the sender); small bodies (guidance) are never held back;
- ``X-Forwarded-For`` is set to the client's address (any copy the client sent is removed) and waitress trusts
  it, as only the front end can reach its socket: the app's ``request.remote_addr`` is the real client.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import signal
import ssl
import tempfile
import threading
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

log = logging.getLogger("vantage.server")

MULTIPART = re.compile(rb"\r\ncontent-type:[ \t]*multipart/form-data")  # in a lower-cased head
VIDEO_ROUTE = re.compile(rb"put /api/v1/sessions/[0-9a-f]{32}/video(?:\?[^ ]*)? http/1\.[01]\r\n")  # ditto
VIDEO_TYPE = re.compile(rb"\r\ncontent-type:[ \t]*video/(?:mp4|quicktime|webm)[ \t]*(?:;[^\r]*)?\r\n")
# headers only the front end may set (compared lower-case, '_' as '-'; waitress drops names with '_' anyway)
FRONT_HEADERS = {
    b"x-forwarded-for",
    b"x-forwarded-proto",
    b"x-forwarded-host",
    b"x-forwarded-port",
    b"x-forwarded-by",
    b"forwarded",
    b"x-real-ip",
}


@dataclass
class FrontLimits:
    """What one connection, and one client address, may hold (docs/server.md, "Limits")."""

    header_timeout_s: float = 10.0  # from a request's first byte to the end of its head
    idle_timeout_s: float = 75.0  # a keep-alive connection waiting for its next request
    body_timeout_s: float = 60.0  # the longest pause inside a body (a slow phone upload keeps moving)
    per_client: int = 32
    max_connections: int = 1000  # all clients together
    max_upload_bytes: int = 26 * 1024 * 1024 + 64 * 1024  # an image upload (set from --max-image-mb)
    max_video_bytes: int = 300 * 1024 * 1024  # PUT .../video, the one route for a large body (--max-video-mb)
    max_body_bytes: int = 64 * 1024  # every other route takes small JSON (a guidance request is 0.5 kB)
    connects_per_s: float = 4.0  # new connections per client address (bursts of connect_burst) ...
    connect_burst: int = 64  # ... beyond, they are closed at once, before any TLS handshake
    # a request the front end refuses (408, 411, 413, 431, ...; not per_client's 503) also spends this many of
    # its address's new connections: an address that keeps sending what is refused soon gets no TLS handshakes
    # (each costs the front end about a millisecond of CPU, which comes out of the phones' tail); a phone that
    # sends one over-long upload loses 8 of 64
    refusal_penalty: int = 8
    max_head_bytes: int = 64 * 1024
    # upload bodies (the only large ones; small bodies are never held back, so guidance never waits here) per
    # client address: bursts of 32 MiB at full speed (a whole image), then 8 MB/s (a school's 30 phones behind
    # one NAT uploading a view every 2 s use about 5) ...
    client_bytes_per_s: float = 8e6
    client_burst_bytes: int = 32 * 1024 * 1024
    # ... and all clients together (more than phones on one Wi-Fi send): bytes pushed as fast as loopback allows,
    # from many addresses, cannot take the front end's CPU from the phones' guidance
    total_bytes_per_s: float = 32e6
    total_burst_bytes: int = 64 * 1024 * 1024


def _quiet_tls_errors(loop, context) -> None:
    """A phone that does not trust the CA yet fails the handshake: one log line, not a traceback."""
    exc = context.get("exception")
    if isinstance(exc, (ssl.SSLError, ConnectionError, TimeoutError)):
        log.info("TLS connection failed: %s", exc)
        return
    loop.default_exception_handler(context)


def _spend(bucket: list[float], n: int, now: float, rate: float, burst: float) -> float:
    """Take ``n`` from a [tokens, last refill] bucket; the seconds until it is no longer overdrawn."""
    bucket[0] = min(burst, bucket[0] + (now - bucket[1]) * rate) - n
    bucket[1] = now
    return -bucket[0] / rate if bucket[0] < 0 else 0.0


class Refused(Exception):
    """A request the front end answers itself (status, message) and then closes the connection."""

    def __init__(self, status: int, code: str, message: str, retry_after: int | None = None, linger: bool = False):
        super().__init__(message)
        self.status, self.code, self.message, self.retry_after = status, code, message, retry_after
        self.linger = linger  # an upload refused at its body (a phone's doing): closed lingering, so it sees why


REASONS = {
    400: "Bad Request",
    408: "Request Timeout",
    411: "Length Required",
    413: "Content Too Large",
    415: "Unsupported Media Type",
    431: "Request Header Fields Too Large",
    503: "Service Unavailable",
}


def error_bytes(status: int, code: str, message: str, retry_after: int | None = None) -> bytes:
    body = json.dumps({"error": {"code": code, "message": message}}).encode()
    head = [
        f"HTTP/1.1 {status} {REASONS.get(status, 'Error')}",
        "Content-Type: application/json",
        f"Content-Length: {len(body)}",
        "Connection: close",
        "Cache-Control: no-store",
    ]
    if retry_after is not None:
        head.append(f"Retry-After: {retry_after}")
    return ("\r\n".join(head) + "\r\n\r\n").encode() + body


def too_large(limit: int, kind: str, length: int | None = None) -> Refused:
    """The 413 for a body over its route's limit; an upload's (a phone's doing) is closed lingering, so it sees why."""
    size = f" ({length} bytes)" if length is not None else ""
    if kind == "video":
        message = (
            f"the video{size} is larger than this server's limit of {limit} bytes; trim or re-encode it, "
            f"or start the server with a larger --max-video-mb"
        )
    else:
        message = f"the body{size} is larger than this route takes ({limit} bytes)"
    return Refused(413, "too_large", message, linger=kind != "small")


class _Buffer:
    """A sink with a stream writer's write/drain that keeps what it gets (a small body read ahead)."""

    def __init__(self):
        self.data = bytearray()

    def write(self, data: bytes) -> None:
        self.data += data

    async def drain(self) -> None:
        return None


class Connection:
    """One client connection; ``idle`` while it waits between requests: after one request at least, a keep-alive
    connection a newcomer from the same address may close (a fresh one that sends nothing is no such thing)."""

    def __init__(self, writer: asyncio.StreamWriter):
        self.writer = writer
        self.idle = False
        self.requests = 0

    def close(self) -> None:
        try:
            self.writer.close()
        except (OSError, RuntimeError):
            pass


class Front:
    """The listener on (host, port), TLS with ``context`` or plain without, relaying requests to a unix socket."""

    def __init__(
        self, host: str, port: int, context: ssl.SSLContext | None, upstream: Path, limits: FrontLimits | None = None
    ):
        self.host, self.port, self.context, self.upstream = host, port, context, str(upstream)
        self.limits = limits or FrontLimits()
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self._server: asyncio.Server | None = None
        self._clients: dict[str, list[Connection]] = defaultdict(list)
        self._total = 0
        self._bytes: dict[str, list[float]] = {}  # client -> [tokens, last refill] for body bytes
        self._all_bytes = [float(self.limits.total_burst_bytes), 0.0]
        self._connects: dict[str, list[float]] = {}  # client -> [tokens, last refill] for new connections
        self.thread = threading.Thread(target=self._run, name="vantage-front", daemon=True)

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
            # TLS starts in _handle, after admission: a refused client costs no handshake
            server = self.loop.run_until_complete(
                asyncio.start_server(self._handle, self.host, self.port, backlog=512, limit=self.limits.max_head_bytes)
            )
            self._server = server
            self.port = server.sockets[0].getsockname()[1]
        except BaseException as exc:  # report a bind failure to the starting thread
            self.error = exc
            self.ready.set()
            return
        self.ready.set()
        self.loop.run_forever()

    # ------------------------------------------------------------ admission

    def _admit(self, peer: str, conn: Connection) -> bool:
        mine = self._clients[peer]
        if len(mine) >= self.limits.per_client:
            for other in [c for c in mine if c.idle and c.requests][: len(mine) - self.limits.per_client + 1]:
                other.close()  # an idle keep-alive connection: its browser opens a new one when it needs one
                mine.remove(other)
                self._total -= 1
        if len(mine) >= self.limits.per_client or self._total >= self.limits.max_connections:
            return False
        mine.append(conn)
        self._total += 1
        return True

    async def _throttle(self, peer: str, n: int) -> None:
        """Spend ``n`` body bytes of ``peer``'s and everyone's budget; wait while one is overdrawn (reading from
        the connection pauses meanwhile, so TCP slows the sender)."""
        lim, now = self.limits, self.loop.time()
        bucket = self._bytes.get(peer)
        if bucket is None:
            bucket = self._bytes[peer] = [float(lim.client_burst_bytes), now]
            if len(self._bytes) > 10_000:  # forget the addresses with full buckets
                self._bytes = {
                    k: b
                    for k, b in self._bytes.items()
                    if b[0] + (now - b[1]) * lim.client_bytes_per_s < lim.client_burst_bytes or k == peer
                }
        wait = max(
            _spend(bucket, n, now, lim.client_bytes_per_s, lim.client_burst_bytes),
            _spend(self._all_bytes, n, now, lim.total_bytes_per_s, lim.total_burst_bytes),
        )
        if wait > 0:
            await asyncio.sleep(wait)

    def _leave(self, peer: str, conn: Connection) -> None:
        mine = self._clients.get(peer)
        if mine is not None and conn in mine:
            mine.remove(conn)
            self._total -= 1
            if not mine:
                del self._clients[peer]

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peername = writer.get_extra_info("peername")
        peer = peername[0] if isinstance(peername, tuple) else "unknown"
        conn = Connection(writer)
        if not self._connect_allowed(peer):  # a flood of new connections: dropped before any TLS work
            conn.close()
            return
        admitted = self._admit(peer, conn)
        try:
            if self.context is not None:
                try:
                    await writer.start_tls(self.context, ssl_handshake_timeout=self.limits.header_timeout_s)
                except (OSError, ssl.SSLError, asyncio.TimeoutError, ConnectionError) as exc:
                    log.info("TLS connection failed: %s", exc)
                    return
            if not admitted:
                await self._refuse(
                    writer,
                    Refused(
                        503,
                        "too_many_connections",
                        f"more than {self.limits.per_client} connections from this address",
                        retry_after=5,
                    ),
                )
                return
            await self._serve(reader, writer, conn, peer)
        finally:
            if admitted:
                self._leave(peer, conn)
            conn.close()

    def _connect_allowed(self, peer: str) -> bool:
        """New connections per client address: ``connects_per_s``, bursts of ``connect_burst``."""
        lim, now = self.limits, self.loop.time()
        bucket = self._connects.get(peer)
        if bucket is None:
            bucket = self._connects[peer] = [float(lim.connect_burst), now]
            if len(self._connects) > 10_000:
                self._connects = {
                    k: b
                    for k, b in self._connects.items()
                    if b[0] + (now - b[1]) * lim.connects_per_s < lim.connect_burst or k == peer
                }
        bucket[0] = min(float(lim.connect_burst), bucket[0] + (now - bucket[1]) * lim.connects_per_s)
        bucket[1] = now
        if bucket[0] < 1:
            return False
        bucket[0] -= 1
        return True

    def _penalize(self, peer: str) -> None:
        """A refused request spends ``refusal_penalty`` of ``peer``'s new connections, into debt (at most two
        penalties: 4 s at the default rate), so a client refused again and again gets one handshake per
        ``(refusal_penalty + 1) / connects_per_s`` seconds (2.25 s by default); its open connections are untouched."""
        bucket = self._connects.get(peer)
        if bucket is not None:
            penalty = self.limits.refusal_penalty
            bucket[0] = max(-2.0 * penalty, bucket[0] - penalty)

    async def _refuse(
        self, writer: asyncio.StreamWriter, refused: Refused, reader: asyncio.StreamReader | None = None
    ) -> None:
        """Answer ``refused`` and close. With ``reader``, a lingering close: what the client still sends is read
        and dropped for a moment (2 s, 8 MiB at most), else closing on unread data would reset the connection
        and the client might never see the answer."""
        try:
            writer.write(error_bytes(refused.status, refused.code, refused.message, refused.retry_after))
            await asyncio.wait_for(writer.drain(), 5)
            if reader is not None:
                loop = asyncio.get_running_loop()
                end, budget = loop.time() + 0.25, 64 << 10
                while budget > 0 and loop.time() < end:
                    data = await asyncio.wait_for(reader.read(65536), max(0.01, end - loop.time()))
                    if not data:
                        break
                    budget -= len(data)
        except (OSError, ssl.SSLError, asyncio.TimeoutError, RuntimeError):
            pass
        try:
            writer.close()
        except (OSError, RuntimeError):
            pass

    # ------------------------------------------------------------ relaying

    async def _serve(self, reader, writer, conn: Connection, peer: str) -> None:
        lim = self.limits
        up_writer, pump = None, None
        try:
            while True:
                conn.idle = True
                # a fresh connection must start its request as fast as it must finish the head
                wait = lim.idle_timeout_s if conn.requests else lim.header_timeout_s
                try:
                    first = await asyncio.wait_for(reader.read(1), wait)
                except (asyncio.TimeoutError, OSError, ssl.SSLError):
                    return
                conn.idle = False
                if not first:
                    return
                try:
                    rest = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), lim.header_timeout_s)
                except asyncio.TimeoutError:
                    raise Refused(
                        408, "header_timeout", f"the request head took longer than {lim.header_timeout_s:g} s to arrive"
                    ) from None
                except asyncio.LimitOverrunError:
                    raise Refused(
                        431, "headers_too_large", f"the request head is larger than {lim.max_head_bytes} bytes"
                    ) from None
                except asyncio.IncompleteReadError:
                    return
                head, length, chunked, limit, kind = self._rewrite(first + rest, peer)
                conn.requests += 1
                if kind != "small":  # an upload: relayed to waitress as it comes
                    up_writer, pump = await self._upstream(up_writer, pump, writer)
                    up_writer.write(head)
                    sink = up_writer
                else:  # small: read whole first, so a refused body never reaches waitress (nor its GIL)
                    sink = _Buffer()
                metered = peer if sink is up_writer else None  # only uploads spend the byte budgets
                if chunked:
                    await self._relay_chunked(reader, sink, limit, kind, metered)
                elif length:
                    await self._relay_exact(reader, sink, length, metered)
                if isinstance(sink, _Buffer):
                    up_writer, pump = await self._upstream(up_writer, pump, writer)
                    up_writer.write(head + bytes(sink.data))
                assert up_writer is not None  # (either branch opened it)
                await up_writer.drain()
        except Refused as refused:
            if up_writer is not None:
                up_writer.close()
            if pump is not None:
                pump.cancel()
            # an over-long upload gets a lingering close, so the phone sees why; a JSON route's over-long body
            # is no phone's doing and gets none (the lingering is what a flood of them would cost)
            self._penalize(peer)
            await self._refuse(writer, refused, reader if refused.linger else None)
        except (OSError, ssl.SSLError, asyncio.IncompleteReadError, asyncio.TimeoutError, RuntimeError):
            pass
        finally:
            if up_writer is not None and pump is not None and not pump.done():
                # the client is done sending; its last response may still be on its way: half-close towards
                # waitress (which then closes once it has answered) and let the pump finish
                try:
                    up_writer.write_eof()
                    await asyncio.wait_for(asyncio.shield(pump), 30)
                except (asyncio.TimeoutError, asyncio.CancelledError, OSError, RuntimeError):
                    pump.cancel()
            if up_writer is not None:
                try:
                    up_writer.close()
                except (OSError, RuntimeError):
                    pass

    async def _upstream(self, up_writer, pump, writer):
        """The connection to waitress (a new one once waitress closed the last) and its response pump."""
        if up_writer is not None and not up_writer.is_closing():
            return up_writer, pump
        if pump is not None:
            await pump
        try:
            up_reader, up_writer = await asyncio.open_unix_connection(self.upstream)
        except OSError:
            raise Refused(503, "unavailable", "the server is not accepting requests now", retry_after=2) from None
        return up_writer, asyncio.ensure_future(self._pump(up_reader, writer))

    def _limit_for(self, head: bytes) -> tuple[int, str]:
        """(body limit, kind): uploads (multipart with a token: a stranger's request has none) may be large, a
        session's video larger still (kinds "upload", "video": streamed); JSON and all else not ("small": read
        whole before waitress sees them)."""
        lower = head.lower()
        if b"\r\nauthorization:" not in lower:
            return self.limits.max_body_bytes, "small"
        if VIDEO_ROUTE.match(lower):
            if not VIDEO_TYPE.search(lower):  # refused at the head: a wrong type must not send 300 MB first
                raise Refused(
                    415,
                    "unsupported_media_type",
                    "send the video file itself as the request body with "
                    "'Content-Type: video/mp4', 'video/quicktime' or 'video/webm' (not multipart/form-data)",
                    linger=True,
                )
            return self.limits.max_video_bytes, "video"
        if MULTIPART.search(lower):
            return self.limits.max_upload_bytes, "upload"
        return self.limits.max_body_bytes, "small"

    def _rewrite(self, head: bytes, peer: str) -> tuple[bytes, int, bool, int, str]:
        """The head to forward (front-end headers replaced), how its body is framed and what it may be:
        (head, length, chunked, limit, kind)."""
        lines = head[:-4].split(b"\r\n")
        request_line, out = lines[0], [lines[0]]
        if request_line.count(b" ") != 2:
            raise Refused(400, "bad_request", "malformed request line")
        length, chunked, lengths = 0, False, set()
        for line in lines[1:]:
            name, sep, value = line.partition(b":")
            if not sep:
                raise Refused(400, "bad_request", "malformed header line")
            key = name.strip().lower().replace(b"_", b"-")
            if key in FRONT_HEADERS:
                continue
            value = value.strip()
            if key == b"content-length":
                if not value.isdigit():
                    raise Refused(400, "bad_request", "Content-Length must be a whole number")
                lengths.add(int(value))
            elif key == b"transfer-encoding":
                if value.lower() != b"chunked":
                    raise Refused(400, "bad_request", "only Transfer-Encoding: chunked is accepted")
                chunked = True
            out.append(line)
        if len(lengths) > 1 or (lengths and chunked):
            raise Refused(400, "bad_request", "conflicting Content-Length / Transfer-Encoding")
        length = lengths.pop() if lengths else 0
        limit, kind = self._limit_for(head)
        if chunked and kind == "small":
            # browsers send small JSON with a Content-Length; refusing a chunked one at the head means a flood
            # of endless bodies costs the front end no reading at all
            raise Refused(411, "length_required", "send this request's body with a Content-Length (not chunked)")
        if length > limit:
            raise too_large(limit, kind, length)
        out.append(b"X-Forwarded-For: " + peer.encode())
        return b"\r\n".join(out) + b"\r\n\r\n", length, chunked, limit, kind

    async def _relay_exact(self, reader, up_writer, length: int, peer: str | None) -> None:
        left = length
        while left > 0:
            data = await asyncio.wait_for(reader.read(min(left, 65536)), self.limits.body_timeout_s)
            if not data:
                raise asyncio.IncompleteReadError(b"", left)
            if peer is not None:
                await self._throttle(peer, len(data))
            up_writer.write(data)
            await up_writer.drain()
            left -= len(data)

    async def _relay_chunked(self, reader, up_writer, limit: int, kind: str, peer: str | None) -> None:
        total, timeout = 0, self.limits.body_timeout_s
        while True:
            line = await asyncio.wait_for(reader.readuntil(b"\r\n"), timeout)
            try:
                size = int(line.split(b";", 1)[0].strip(), 16)
            except ValueError:
                raise Refused(400, "bad_request", "malformed chunk size") from None
            total += size
            if total > limit:
                raise too_large(limit, kind)
            up_writer.write(line)
            if size == 0:
                while True:  # trailers, up to the empty line
                    trailer = await asyncio.wait_for(reader.readuntil(b"\r\n"), timeout)
                    up_writer.write(trailer)
                    if trailer == b"\r\n":
                        return
            await self._relay_exact(reader, up_writer, size + 2, peer)

    async def _pump(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
        """Responses, relayed as they come; when waitress closes, the client's connection closes too."""
        try:
            while True:
                data = await src.read(65536)
                if not data:
                    break
                dst.write(data)
                await dst.drain()
        except (OSError, ssl.SSLError, asyncio.IncompleteReadError, RuntimeError):
            pass
        finally:
            try:
                dst.close()
            except (OSError, RuntimeError):
                pass

    def stop(self) -> None:
        def _close():
            if self._server is not None:
                self._server.close()
            self.loop.stop()

        if self.loop.is_running():
            self.loop.call_soon_threadsafe(_close)
        self.thread.join(5)


class FrontProcess:
    """The front end in its own process: relaying bytes then never waits on the app's GIL (nor the app on it)."""

    def __init__(
        self,
        host: str,
        port: int,
        cert: Path | None,
        key: Path | None,
        upstream: Path,
        limits: FrontLimits | None = None,
    ):
        import subprocess
        import sys

        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
        spec = json.dumps(
            {
                "host": host,
                "port": port,
                "cert": str(cert) if cert else None,
                "key": str(key) if key else None,
                "upstream": str(upstream),
                "limits": asdict(limits or FrontLimits()),
            }
        )
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server.app.httpserver", "front", spec],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )

    def start(self) -> int:
        assert self.proc.stdout is not None  # (a pipe)
        line = self.proc.stdout.readline().strip()
        if not line.startswith("port "):
            self.proc.wait(5)
            raise OSError(line or f"the TLS front end exited with code {self.proc.returncode}")
        return int(line.split()[1])

    def stop(self) -> None:
        import subprocess

        try:
            assert self.proc.stdin is not None  # (a pipe)
            self.proc.stdin.close()  # the front end exits when its stdin closes (also if this process dies)
            self.proc.wait(5)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()


def _front_main(spec_text: str) -> int:
    import sys

    spec = json.loads(spec_text)
    host = spec["host"]
    ctx = None
    if spec["cert"]:
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        ctx.load_cert_chain(spec["cert"], spec["key"])
    front = Front(host, int(spec["port"]), ctx, Path(spec["upstream"]), FrontLimits(**spec["limits"]))
    try:
        actual = front.start()
    except OSError as exc:
        print(f"cannot listen on {host}:{spec['port']}: {exc.strerror or exc}", flush=True)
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


def serve(
    app,
    host: str,
    port: int,
    *,
    tls_files=None,
    socket_dir: Path | None = None,
    threads: int = 4,
    on_ready=None,
    limits: FrontLimits | None = None,
) -> None:
    """Run until SIGINT / SIGTERM. ``on_ready(port)`` is called once the listening port is known.
    waitress serves a private unix socket; the front end process (TLS with ``tls_files``, a
    server.app.tls.TlsFiles, else plain HTTP) faces the network and enforces ``limits``."""
    import sys

    from waitress.server import create_server

    # short GIL slices: a request thread waiting for the GIL behind another one costs latency, not throughput
    sys.setswitchinterval(float(os.environ.get("VANTAGE_SWITCH_INTERVAL", "0.0005")))
    limits = limits or FrontLimits()
    if socket_dir is None:
        raise ValueError("serve() needs a socket_dir for waitress's unix socket")
    sock = Path(socket_dir) / "waitress.sock"
    sock.unlink(missing_ok=True)
    # waitress spools request bodies to temporary files (tempfile.TemporaryFile, unlinked at once): keep them in the
    # data dir (0700, on the disk the storage checks watch) rather than the system's temp folder, which may be a
    # small RAM-backed tmpfs that other users share
    spool = Path(socket_dir) / "spool"
    spool.mkdir(mode=0o700, exist_ok=True)
    tempfile.tempdir = str(spool)
    server = create_server(
        app,
        unix_socket=str(sock),
        unix_socket_perms="600",
        url_scheme="https" if tls_files else "http",
        threads=threads,
        channel_timeout=60,
        ident="vantage",
        connection_limit=limits.max_connections + 16,
        max_request_body_size=max(limits.max_upload_bytes, limits.max_video_bytes),
        max_request_header_size=limits.max_head_bytes + 1024,
        # only the front end can reach the socket, and it sets X-Forwarded-For to the client's address
        trusted_proxy="*",
        trusted_proxy_count=1,
        trusted_proxy_headers={"x-forwarded-for"},
        clear_untrusted_proxy_headers=True,
    )
    front = FrontProcess(
        host, port, tls_files.cert if tls_files else None, tls_files.key if tls_files else None, sock, limits
    )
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
        front.stop()
        server.close()
        try:
            os.unlink(sock)
        except FileNotFoundError:
            pass


if __name__ == "__main__":
    import sys

    if len(sys.argv) == 3 and sys.argv[1] == "front":
        sys.exit(_front_main(sys.argv[2]))
    sys.exit("usage: python -m server.app.httpserver front SPEC_JSON")
