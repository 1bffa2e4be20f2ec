"""The task queue both sides share: a Celery app on Redis (JSON messages only), the queue URL, Redis clients.

Celery, not a queue of ours: acks late (a task is acknowledged when it ends, so a SIGKILLed worker's task is
delivered again after the visibility timeout), a registry of task names (a message naming anything but
``vantage.recommend`` is discarded), ``accept_content=["json"]`` (a pickled message is refused before it is
decoded: whoever can write to Redis must not run code on the workers), retries, and a threads pool. Remote control
(broadcast commands over Redis) is off for the same reason. Celery's result store is not used: a job's progress and
end travel in the claim layer's hash (server.app.claims), which the server reads.
"""

from __future__ import annotations

from urllib.parse import urlsplit, urlunsplit

from server.errors import VantageError

TASK = "vantage.recommend"
QUEUE = "vantage.jobs"
MESSAGE_FORMAT = "vantage.job/1"
VISIBILITY_TIMEOUT_S = 600  # a task not acknowledged this long is delivered again (the lease drops the copy)
RESTORE_INTERVAL_S = 5  # how often a worker looks for such tasks (kombu's unacked_restore_interval)


def check_url(url: str, what: str = "--queue") -> str:
    """``url`` if it is a Redis URL (redis://[:PASSWORD@]HOST[:PORT][/DB], rediss:// with TLS); else a one-line
    error that never repeats the password."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError:
        raise VantageError(f"{what} must be a Redis URL like redis://HOST:6379/0, got {redact(url)!r}") from None
    if parts.scheme not in ("redis", "rediss") or not parts.hostname:
        raise VantageError(
            f"{what} must be a Redis URL like redis://HOST:6379/0 (or redis://:PASSWORD@HOST:6379/0), "
            f"got {redact(url)!r}"
        )
    db = parts.path.strip("/")
    if db and not db.isdigit():
        raise VantageError(f"{what}: the database in {redact(url)!r} must be a number (redis://HOST:6379/0)")
    if port is not None and not 0 < port < 65536:
        raise VantageError(f"{what}: bad port in {redact(url)!r}")
    return url


def redact(url: str) -> str:
    """The URL with its password replaced by ``***`` (for logs, messages and the dashboard)."""
    try:
        parts = urlsplit(url)
        if parts.password is None:
            return url
        user = parts.username or ""
        host = parts.hostname or ""
        if ":" in host:
            host = f"[{host}]"
        netloc = f"{user}:***@{host}" + (f":{parts.port}" if parts.port else "")
        return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))
    except ValueError:
        return "<a malformed URL>"


def redis_client(url: str, timeout_s: float = 2.0):
    """A redis-py client with short timeouts: an unreachable Redis is an answer in seconds, never a hang."""
    import redis

    return redis.Redis.from_url(
        url, socket_connect_timeout=timeout_s, socket_timeout=timeout_s, decode_responses=True, health_check_interval=15
    )


def unreachable_errors() -> tuple:
    """The exceptions that mean "Redis is not there now" (for a 503 or a retry, never a traceback)."""
    import redis
    from kombu.exceptions import OperationalError

    return (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, OperationalError, OSError)


def celery_app(url: str, visibility_timeout_s: float = VISIBILITY_TIMEOUT_S):
    from celery import Celery

    app = Celery("vantage", broker=url, set_as_current=False)
    app.conf.update(
        task_serializer="json",
        accept_content=["json"],
        result_serializer="json",
        result_accept_content=["json"],
        event_serializer="json",
        task_ignore_result=True,
        task_store_errors_even_if_ignored=False,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_default_queue=QUEUE,
        task_create_missing_queues=True,
        worker_enable_remote_control=False,
        worker_send_task_events=False,
        task_send_sent_event=False,
        worker_hijack_root_logger=False,
        worker_redirect_stdouts=False,
        worker_disable_rate_limits=True,
        broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,
        broker_channel_error_retry=True,
        worker_cancel_long_running_tasks_on_connection_loss=False,
        broker_transport_options={
            "visibility_timeout": visibility_timeout_s,
            "unacked_restore_interval": RESTORE_INTERVAL_S,
            "unacked_restore_throttle": 1,
            "socket_connect_timeout": 2,
            "socket_timeout": 10,
            "retry_on_timeout": True,
            "health_check_interval": 15,
        },
    )
    return app
