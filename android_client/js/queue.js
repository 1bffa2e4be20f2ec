// A persistent upload queue: nothing is lost on a flaky connection. Every item carries an idempotency key
// (the server stores a retried upload once), is kept in a store until the server confirms it, and is retried
// with exponential backoff and jitter. The store is a small interface so node tests run on an in-memory one;
// the app uses IndexedDB, which keeps Blobs across reloads.
//
// Store interface: put(item) -> Promise, delete(key) -> Promise, all() -> Promise<item[]>.
// Item: {key, url, kind, meta, blob, filename, createdAt, attempts, nextAt, lastError}.

/** Delay before retry number `attempt` (1-based): base * 2^(attempt-1), capped, with +-jitter. */
export function backoffDelay(attempt, { baseMs = 500, maxMs = 30000, jitter = 0.2, random = Math.random } = {}) {
  const raw = Math.min(maxMs, baseMs * 2 ** Math.max(0, attempt - 1));
  const spread = raw * jitter * (2 * random() - 1);
  return Math.max(0, Math.round(raw + spread));
}

/** Whether an HTTP status means "try again later" rather than "this upload is wrong". */
export function isRetryableStatus(status) {
  return status === 0 || status === 408 || status === 425 || status === 429 || status >= 500;
}

export class MemoryStore {
  constructor() { this.items = new Map(); }
  async put(item) { this.items.set(item.key, { ...item }); }
  async delete(key) { this.items.delete(key); }
  async all() { return [...this.items.values()].map((it) => ({ ...it })); }
}

/** IndexedDB-backed store (browser only). */
export class IndexedDBStore {
  constructor(dbName = "vantage-uploads", storeName = "uploads", idb = globalThis.indexedDB) {
    this.storeName = storeName;
    this.ready = new Promise((resolve, reject) => {
      if (!idb) { reject(new Error("IndexedDB is not available")); return; }
      const req = idb.open(dbName, 1);
      req.onupgradeneeded = () => req.result.createObjectStore(storeName, { keyPath: "key" });
      req.onsuccess = () => resolve(req.result);
      req.onerror = () => reject(req.error);
    });
  }
  async _tx(mode, fn) {
    const db = await this.ready;
    return new Promise((resolve, reject) => {
      const tx = db.transaction(this.storeName, mode);
      const store = tx.objectStore(this.storeName);
      let result;
      const req = fn(store);
      if (req) req.onsuccess = () => { result = req.result; };
      tx.oncomplete = () => resolve(result);
      tx.onerror = () => reject(tx.error);
      tx.onabort = () => reject(tx.error || new Error("IndexedDB transaction aborted"));
    });
  }
  put(item) { return this._tx("readwrite", (s) => s.put(item)); }
  delete(key) { return this._tx("readwrite", (s) => s.delete(key)); }
  all() { return this._tx("readonly", (s) => s.getAll()); }
}

/**
 * The queue. `send(item)` performs the upload and resolves to {status, body}; it throws on a network error.
 * Success (2xx) removes the item and calls onDone(item, body); a retryable failure (network, 408, 429, 5xx)
 * schedules a retry; any other 4xx is permanent: the item is dropped and onFailed(item, status, body) told.
 */
export class UploadQueue {
  constructor({ store, send, now = () => Date.now(), setTimer = (fn, ms) => setTimeout(fn, ms),
    clearTimer = (h) => clearTimeout(h), baseMs = 500, maxMs = 30000, random = Math.random,
    onDone = () => {}, onFailed = () => {}, onChange = () => {} }) {
    Object.assign(this, { store, send, now, setTimer, clearTimer, baseMs, maxMs, random, onDone, onFailed, onChange });
    this._timer = null;
    this._flushing = null;
    this.online = true;
  }

  /** Add an upload; returns the stored item. The key defaults to meta.idempotency_key. */
  async enqueue({ url, kind = "view", meta, blob, filename = "image.jpg", key }) {
    const k = key || (meta && meta.idempotency_key);
    if (!k) throw new TypeError("an upload needs an idempotency key");
    const item = { key: k, url, kind, meta, blob, filename, createdAt: this.now(), attempts: 0, nextAt: 0, lastError: null };
    await this.store.put(item);
    this.onChange(await this.pending());
    this.kick();
    return item;
  }

  async pending() { return (await this.store.all()).length; }

  /** Start a flush now (coalesced with one already running). */
  kick() {
    if (this._timer) { this.clearTimer(this._timer); this._timer = null; }
    if (!this._flushing) {
      this._flushing = this.flush().finally(() => { this._flushing = null; });
    }
    return this._flushing;
  }

  /** Send every item that is due, oldest first; schedule a timer for the next one that is not. */
  async flush() {
    const items = (await this.store.all()).sort((a, b) => a.createdAt - b.createdAt);
    let next = Infinity;
    for (const item of items) {
      const t = this.now();
      if (item.nextAt > t) { next = Math.min(next, item.nextAt); continue; }
      let status = 0;
      let body = null;
      try {
        ({ status, body } = await this.send(item));
      } catch (err) {
        status = 0;
        body = { error: { code: "network", message: String(err && err.message || err) } };
      }
      if (status >= 200 && status < 300) {
        await this.store.delete(item.key);
        this.online = true;
        this.onDone(item, body);
      } else if (isRetryableStatus(status)) {
        item.attempts += 1;
        item.lastError = body && body.error ? body.error.message || body.error.code : `HTTP ${status}`;
        item.nextAt = this.now() + backoffDelay(item.attempts, { baseMs: this.baseMs, maxMs: this.maxMs, random: this.random });
        if (status === 0) this.online = false;
        await this.store.put(item);
        next = Math.min(next, item.nextAt);
        if (status === 0) {
          // The network is down: the rest would fail the same way; try them with this one.
          for (const rest of items.slice(items.indexOf(item) + 1)) next = Math.min(next, Math.max(rest.nextAt, item.nextAt));
          break;
        }
      } else {
        await this.store.delete(item.key);
        this.onFailed(item, status, body);
      }
    }
    this.onChange(await this.pending());
    if (next < Infinity) {
      const delay = Math.max(0, next - this.now());
      this._timer = this.setTimer(() => { this._timer = null; this.kick(); }, delay);
    }
  }
}

/** A `send` for UploadQueue over fetch: multipart `image` + `meta` JSON, with the bearer token. */
export function makeFetchSender({ token, fetchImpl = globalThis.fetch }) {
  return async (item) => {
    const form = new FormData();
    form.append("image", item.blob, item.filename);
    form.append("meta", JSON.stringify(item.meta));
    const res = await fetchImpl(item.url, {
      method: "POST",
      headers: { Authorization: `Bearer ${token}`, "Idempotency-Key": item.key },
      body: form,
    });
    let body = null;
    try { body = await res.json(); } catch { body = null; }
    return { status: res.status, body };
  };
}
