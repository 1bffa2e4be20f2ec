"""The thin claim layer over the task queue: one Redis hash per job and a lease with a heartbeat.

Celery delivers a job at least once (a killed worker's task comes back after the visibility timeout; a job that runs
longer than it is delivered a second time). Exactly-once *completion* is decided here, by Lua scripts (atomic in
Redis): a delivery claims the job only when it is not finished and no live lease holds it (a re-delivered copy
whose lease is alive is dropped; an expired lease is taken over, counting an attempt), and only the attempt whose
token the job still carries may commit its end. The server reads the hash to mirror progress into its jobs table.

Keys (``PREFIX`` = ``vantage``): ``PREFIX:job:<id>`` (hash: state, message, names, attempts, token, worker, stage,
fraction, error, last_error, cancel, result, times), ``PREFIX:lease:<id>`` (the holding attempt's token, with a TTL
renewed by its heartbeat), ``PREFIX:workers`` (sorted set: worker name -> last heartbeat, for the dashboard).
Every value is a string or JSON: nothing in Redis is ever unpickled or executed.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

MAX_ATTEMPTS = 3
FINAL = ("done", "failed", "cancelled")
FINISHED_TTL_S = 86400  # a finished job's hash stays a day, so a late re-delivered copy still sees it finished

_CLAIM = """
local state = redis.call('HGET', KEYS[1], 'state')
if not state then return {'unknown', '0'} end
if state == 'done' or state == 'failed' or state == 'cancelled' then return {'finished', '0'} end
if redis.call('EXISTS', KEYS[2]) == 1 then return {'leased', '0'} end
if redis.call('HGET', KEYS[1], 'cancel') == '1' then
  redis.call('HSET', KEYS[1], 'state', 'cancelled', 'updated', ARGV[5], 'finished', ARGV[5])
  return {'cancelled', '0'}
end
local attempts = tonumber(redis.call('HGET', KEYS[1], 'attempts') or '0')
if state == 'running' then
  local who = redis.call('HGET', KEYS[1], 'worker') or 'a worker'
  redis.call('HSET', KEYS[1], 'last_error', 'the worker running it (' .. who .. ') stopped in the middle of the job')
end
if attempts >= tonumber(ARGV[4]) then
  redis.call('HSET', KEYS[1], 'state', 'failed', 'error', redis.call('HGET', KEYS[1], 'last_error') or 'failed',
             'updated', ARGV[5], 'finished', ARGV[5])
  return {'exhausted', tostring(attempts)}
end
redis.call('HSET', KEYS[1], 'state', 'running', 'token', ARGV[1], 'worker', ARGV[2], 'attempts', tostring(attempts + 1),
           'stage', 'starting', 'fraction', '0', 'started', ARGV[5], 'updated', ARGV[5], 'heartbeat', ARGV[5])
redis.call('SET', KEYS[2], ARGV[1], 'PX', ARGV[3])
return {'claimed', tostring(attempts + 1)}
"""

_RENEW = """
if redis.call('HGET', KEYS[1], 'token') ~= ARGV[1] or redis.call('HGET', KEYS[1], 'state') ~= 'running' then
  return -1
end
redis.call('SET', KEYS[2], ARGV[1], 'PX', ARGV[2])
redis.call('HSET', KEYS[1], 'heartbeat', ARGV[3])
if redis.call('HGET', KEYS[1], 'cancel') == '1' then return 1 end
return 0
"""

_PROGRESS = """
if redis.call('HGET', KEYS[1], 'token') ~= ARGV[1] or redis.call('HGET', KEYS[1], 'state') ~= 'running' then
  return 0
end
redis.call('HSET', KEYS[1], 'stage', ARGV[2], 'fraction', ARGV[3], 'updated', ARGV[4])
return 1
"""

_FINISH = """
if redis.call('HGET', KEYS[1], 'token') ~= ARGV[1] or redis.call('HGET', KEYS[1], 'state') ~= 'running' then
  return 0
end
redis.call('HSET', KEYS[1], 'state', ARGV[2], 'error', ARGV[3], 'result', ARGV[4], 'updated', ARGV[5],
           'finished', ARGV[5])
if ARGV[2] == 'done' then redis.call('HSET', KEYS[1], 'fraction', '1', 'stage', 'done') end
redis.call('DEL', KEYS[2])
return 1
"""

_FAIL_ATTEMPT = """
if redis.call('HGET', KEYS[1], 'token') ~= ARGV[1] or redis.call('HGET', KEYS[1], 'state') ~= 'running' then
  return 'lost'
end
redis.call('DEL', KEYS[2])
redis.call('HSET', KEYS[1], 'last_error', ARGV[2], 'updated', ARGV[4])
if redis.call('HGET', KEYS[1], 'cancel') == '1' then
  redis.call('HSET', KEYS[1], 'state', 'cancelled', 'finished', ARGV[4])
  return 'cancelled'
end
if tonumber(redis.call('HGET', KEYS[1], 'attempts') or '0') >= tonumber(ARGV[3]) then
  redis.call('HSET', KEYS[1], 'state', 'failed', 'error', ARGV[2], 'finished', ARGV[4])
  return 'failed'
end
redis.call('HSET', KEYS[1], 'state', 'queued')
return 'retry'
"""

_CANCEL = """
local state = redis.call('HGET', KEYS[1], 'state')
if not state then return 'unknown' end
redis.call('HSET', KEYS[1], 'cancel', '1')
redis.call('EXPIRE', KEYS[1], ARGV[2])  -- (a job cancelled with its session has no one left to forget it)
if state == 'queued' then
  redis.call('HSET', KEYS[1], 'state', 'cancelled', 'updated', ARGV[1], 'finished', ARGV[1])
  return 'cancelled'
end
return state
"""

_EXPIRE = """
if redis.call('HGET', KEYS[1], 'state') ~= 'running' or redis.call('EXISTS', KEYS[2]) == 1 then return 'alive' end
local who = redis.call('HGET', KEYS[1], 'worker') or 'a worker'
local reason = 'the worker running it (' .. who .. ') stopped in the middle of the job'
redis.call('HSET', KEYS[1], 'last_error', reason, 'updated', ARGV[2])
if redis.call('HGET', KEYS[1], 'cancel') == '1' then
  redis.call('HSET', KEYS[1], 'state', 'cancelled', 'finished', ARGV[2])
  return 'cancelled'
end
if tonumber(redis.call('HGET', KEYS[1], 'attempts') or '0') >= tonumber(ARGV[1]) then
  redis.call('HSET', KEYS[1], 'state', 'failed', 'error', reason, 'finished', ARGV[2])
  return 'failed'
end
redis.call('HSET', KEYS[1], 'state', 'queued')
return 'requeued'
"""


@dataclass
class Claim:
    """What one delivery of a job got: ``claimed`` (run it, attempt ``attempt``) or why it is dropped."""

    outcome: str  # claimed | leased | finished | cancelled | exhausted | unknown
    attempt: int = 0


@dataclass
class JobState:
    """A job as Redis holds it (None fields: not set yet)."""

    state: str
    attempts: int = 0
    worker: str | None = None
    stage: str = ""
    fraction: float = 0.0
    error: str | None = None
    last_error: str | None = None
    cancel: bool = False
    result: str | None = None
    started: float | None = None
    leased: bool = False
    message: dict | None = None
    names: dict | None = None

    @classmethod
    def from_hash(cls, h: dict, leased: bool) -> "JobState":
        def number(key, default=None):
            try:
                return float(h[key])
            except (KeyError, TypeError, ValueError):
                return default

        def loads(key):
            try:
                value = json.loads(h[key])
            except (KeyError, TypeError, ValueError):
                return None
            return value if isinstance(value, dict) else None

        return cls(
            state=h.get("state", ""),
            attempts=int(number("attempts", 0)),
            worker=h.get("worker") or None,
            stage=h.get("stage", ""),
            fraction=min(1.0, max(0.0, number("fraction", 0.0))),
            error=h.get("error") or None,
            last_error=h.get("last_error") or None,
            cancel=h.get("cancel") == "1",
            result=h.get("result") or None,
            started=number("started"),
            leased=leased,
            message=loads("message"),
            names=loads("names"),
        )


class JobClaims:
    """The claim layer on one Redis client (redis-py, ``decode_responses=True``)."""

    def __init__(self, client, prefix: str = "vantage"):
        self.r = client
        self.prefix = prefix
        self._claim = client.register_script(_CLAIM)
        self._renew = client.register_script(_RENEW)
        self._progress = client.register_script(_PROGRESS)
        self._finish = client.register_script(_FINISH)
        self._fail = client.register_script(_FAIL_ATTEMPT)
        self._cancel = client.register_script(_CANCEL)
        self._expire = client.register_script(_EXPIRE)

    def keys(self, job_id: str) -> list[str]:
        return [f"{self.prefix}:job:{job_id}", f"{self.prefix}:lease:{job_id}"]

    # ------------------------------------------------------------ the server's side

    def queued(self, job_id: str, message: dict, names: dict | None = None) -> None:
        """A new job (or one Redis lost, sent again): state queued, its message kept for re-sending."""
        key = self.keys(job_id)[0]
        with self.r.pipeline() as pipe:
            pipe.delete(key)
            pipe.hset(
                key,
                mapping={
                    "state": "queued",
                    "attempts": 0,
                    "message": json.dumps(message),
                    "names": json.dumps(names or {}),
                    "created": time.time(),
                },
            )
            pipe.execute()

    def cancel(self, job_id: str) -> str:
        """Asks the job to stop; a job no worker has claimed is cancelled at once. -> its state now."""
        return self._cancel(keys=self.keys(job_id), args=[time.time(), FINISHED_TTL_S])

    def expire(self, job_id: str, max_attempts: int = MAX_ATTEMPTS) -> str:
        """A running job whose lease is gone (its worker stopped): queued again for another worker (``requeued``),
        or ``failed`` after ``max_attempts``; ``alive`` when its lease is held (nothing done)."""
        return self._expire(keys=self.keys(job_id), args=[max_attempts, time.time()])

    def snapshot(self, job_ids: list[str]) -> dict[str, JobState | None]:
        """Each job's state in one round trip (None: Redis does not know it)."""
        with self.r.pipeline(transaction=False) as pipe:
            for job_id in job_ids:
                key, lease = self.keys(job_id)
                pipe.hgetall(key)
                pipe.exists(lease)
            values = pipe.execute()
        out = {}
        for i, job_id in enumerate(job_ids):
            h, leased = values[2 * i], values[2 * i + 1]
            out[job_id] = JobState.from_hash(h, bool(leased)) if h else None
        return out

    def forget(self, job_id: str) -> None:
        """The server has the job's end: its hash stays a day (late copies still see it finished), then goes."""
        self.r.expire(self.keys(job_id)[0], FINISHED_TTL_S)

    def live_workers(self, within_s: float = 30.0) -> list[str]:
        key = f"{self.prefix}:workers"
        now = time.time()
        self.r.zremrangebyscore(key, "-inf", now - 10 * within_s)
        return list(self.r.zrangebyscore(key, now - within_s, "+inf"))

    # ------------------------------------------------------------ a worker's side

    def worker_alive(self, name: str) -> None:
        self.r.zadd(f"{self.prefix}:workers", {name: time.time()})

    def worker_gone(self, name: str) -> None:
        self.r.zrem(f"{self.prefix}:workers", name)

    def claim(self, job_id: str, worker: str, token: str, lease_s: float, max_attempts: int = MAX_ATTEMPTS) -> Claim:
        outcome, attempt = self._claim(
            keys=self.keys(job_id), args=[token, worker, int(lease_s * 1000), max_attempts, time.time()]
        )
        return Claim(outcome, int(attempt))

    def renew(self, job_id: str, token: str, lease_s: float) -> int:
        """The heartbeat: 0 held, 1 held and cancel asked, -1 lost (another attempt holds the job, or it ended)."""
        return int(self._renew(keys=self.keys(job_id), args=[token, int(lease_s * 1000), time.time()]))

    def progress(self, job_id: str, token: str, stage: str, fraction: float) -> None:
        self._progress(keys=self.keys(job_id), args=[token, stage, f"{fraction:.4f}", time.time()])

    def finish(self, job_id: str, token: str, state: str, error: str | None = None, result: str | None = None) -> bool:
        """Commit the attempt's end; False when the job is no longer this attempt's (never commits twice)."""
        assert state in FINAL
        return bool(self._finish(keys=self.keys(job_id), args=[token, state, error or "", result or "", time.time()]))

    def fail_attempt(self, job_id: str, token: str, reason: str, max_attempts: int = MAX_ATTEMPTS) -> str:
        """An attempt that failed for a reason that may pass (its process died, an unexpected error): ``retry``
        (queued again), ``failed`` (the last of ``max_attempts``, with this reason), ``cancelled`` or ``lost``."""
        return self._fail(keys=self.keys(job_id), args=[token, reason, max_attempts, time.time()])
