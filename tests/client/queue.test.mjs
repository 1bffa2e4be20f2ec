import test from "node:test";
import assert from "node:assert/strict";
import { UploadQueue, MemoryStore, backoffDelay, isRetryableStatus, makeFetchSender } from "../../android_client/js/queue.js";

// A manual clock and timer so retries are deterministic and instant.
function clock() {
  const c = { t: 0, timers: [] };
  c.now = () => c.t;
  c.setTimer = (fn, ms) => { const h = { at: c.t + ms, fn }; c.timers.push(h); return h; };
  c.clearTimer = (h) => { c.timers = c.timers.filter((x) => x !== h); };
  c.advance = async (ms) => {
    c.t += ms;
    const due = c.timers.filter((h) => h.at <= c.t);
    c.timers = c.timers.filter((h) => h.at > c.t);
    for (const h of due) h.fn();
    await new Promise((r) => setTimeout(r, 0));
  };
  return c;
}

// A server that stores each key once, like issue 8's views endpoint, and can be made to fail.
function fakeServer() {
  const s = { stored: new Map(), calls: 0, failNext: [] };
  s.send = async (item) => {
    s.calls += 1;
    const mode = s.failNext.shift();
    if (mode === "network") throw new TypeError("Failed to fetch");
    if (typeof mode === "number") return { status: mode, body: { error: { code: "x", message: `status ${mode}` } } };
    const first = !s.stored.has(item.key);
    if (first) s.stored.set(item.key, item.meta);
    return { status: first ? 201 : 200, body: { id: item.key } };
  };
  return s;
}

const blob = () => new Blob([new Uint8Array([0xff, 0xd8, 0xff, 0xd9])], { type: "image/jpeg" });

test("backoff doubles, caps and jitters", () => {
  const mid = () => 0.5;
  assert.deepEqual([1, 2, 3, 4].map((a) => backoffDelay(a, { baseMs: 100, random: mid })), [100, 200, 400, 800]);
  assert.equal(backoffDelay(30, { baseMs: 100, maxMs: 5000, random: mid }), 5000);
  assert.equal(backoffDelay(1, { baseMs: 1000, jitter: 0.2, random: () => 0 }), 800);
  assert.equal(backoffDelay(1, { baseMs: 1000, jitter: 0.2, random: () => 1 }), 1200);
  assert.ok([0, 408, 429, 500, 503].every(isRetryableStatus));
  assert.ok(![400, 401, 404, 413].some(isRetryableStatus));
});

test("uploads survive a flaky network and are stored once", async () => {
  const c = clock();
  const server = fakeServer();
  const store = new MemoryStore();
  const done = [];
  const q = new UploadQueue({ store, send: server.send, now: c.now, setTimer: c.setTimer, clearTimer: c.clearTimer,
    baseMs: 100, random: () => 0.5, onDone: (item) => done.push(item.key) });
  server.failNext = ["network", 503, 429];
  await q.enqueue({ url: "/v", meta: { idempotency_key: "a", width: 1, height: 1 }, blob: blob() });
  await q._flushing;
  assert.equal(await q.pending(), 1);
  assert.equal(q.online, false);
  for (let i = 0; i < 6 && (await q.pending()); i++) { await c.advance(10000); await q._flushing; }
  assert.equal(await q.pending(), 0);
  assert.deepEqual(done, ["a"]);
  assert.equal(server.calls, 4);
  assert.equal(server.stored.size, 1);
});

test("a retry whose first attempt did reach the server is not stored twice", async () => {
  const c = clock();
  const stored = new Map();
  let calls = 0;
  // the first call stores the upload but the reply is lost (the connection drops)
  const send = async (item) => {
    calls += 1;
    const first = !stored.has(item.key);
    stored.set(item.key, (stored.get(item.key) || 0) + (first ? 1 : 0));
    if (calls === 1) throw new TypeError("connection reset");
    return { status: first ? 201 : 200, body: {} };
  };
  const q = new UploadQueue({ store: new MemoryStore(), send, now: c.now, setTimer: c.setTimer, clearTimer: c.clearTimer, baseMs: 50 });
  await q.enqueue({ url: "/v", meta: { idempotency_key: "k1" }, blob: blob() });
  await q._flushing;
  await c.advance(1000); await q._flushing;
  assert.equal(calls, 2);
  assert.equal(stored.get("k1"), 1);
  assert.equal(await q.pending(), 0);
});

test("order is kept and a permanent error drops only that item", async () => {
  const c = clock();
  const server = fakeServer();
  const failed = [];
  const order = [];
  const send = async (item) => { order.push(item.key); return server.send(item); };
  const q = new UploadQueue({ store: new MemoryStore(), send, now: c.now, setTimer: c.setTimer, clearTimer: c.clearTimer,
    onFailed: (item, status) => failed.push([item.key, status]) });
  server.failNext = [undefined, 400];
  for (const k of ["v1", "v2", "v3"]) { c.t += 1; await q.enqueue({ url: "/v", meta: { idempotency_key: k }, blob: blob() }); await q._flushing; }
  assert.deepEqual(order, ["v1", "v2", "v3"]);
  assert.deepEqual(failed, [["v2", 400]]);
  assert.deepEqual([...server.stored.keys()], ["v1", "v3"]);
});

test("what is queued survives a restart (a new queue on the same store)", async () => {
  const c = clock();
  const store = new MemoryStore();
  const q1 = new UploadQueue({ store, send: async () => { throw new TypeError("offline"); }, now: c.now, setTimer: c.setTimer, clearTimer: c.clearTimer });
  await q1.enqueue({ url: "/v", meta: { idempotency_key: "p" }, blob: blob() });
  await q1._flushing;
  assert.equal(await q1.pending(), 1);
  const server = fakeServer();
  const q2 = new UploadQueue({ store, send: server.send, now: c.now, setTimer: c.setTimer, clearTimer: c.clearTimer });
  c.t += 60000;
  await q2.kick();
  assert.equal(await q2.pending(), 0);
  assert.ok(server.stored.has("p"));
  await assert.rejects(q2.enqueue({ url: "/v", meta: {}, blob: blob() }), /idempotency key/);
});

test("the fetch sender posts multipart image + meta with the bearer token", async () => {
  let seen;
  const fetchImpl = async (url, init) => { seen = { url, init }; return new Response(JSON.stringify({ id: "v9" }), { status: 201 }); };
  const send = makeFetchSender({ token: "tok", fetchImpl });
  const r = await send({ key: "k", url: "/api/v1/sessions/s/views", meta: { idempotency_key: "k", width: 2 }, blob: blob(), filename: "a.jpg" });
  assert.equal(r.status, 201);
  assert.equal(r.body.id, "v9");
  assert.equal(seen.init.headers.Authorization, "Bearer tok");
  assert.equal(JSON.parse(seen.init.body.get("meta")).width, 2);
  assert.equal(seen.init.body.get("image").size, 4);
});
