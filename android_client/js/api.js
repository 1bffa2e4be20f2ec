// The session API of issue 8, with the bearer token on every call. Errors carry the server's
// {"error": {"code", "message"}} so the screen can say what went wrong.

export class ApiError extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
}

export class Api {
  constructor({ apiBase, sessionId, token, fetchImpl = globalThis.fetch.bind(globalThis) }) {
    Object.assign(this, { apiBase, sessionId, token, fetchImpl });
  }

  url(path = "") { return `${this.apiBase}/sessions/${encodeURIComponent(this.sessionId)}${path}`; }

  /** ``body``: a JSON value, a FormData (multipart, its own Content-Type) or undefined. */
  async request(method, path, body, { timeoutMs = 15000 } = {}) {
    const json = body !== undefined && !(typeof FormData === "function" && body instanceof FormData);
    const ctrl = typeof AbortController === "function" ? new AbortController() : null;
    const timer = ctrl ? setTimeout(() => ctrl.abort(), timeoutMs) : null;
    try {
      const res = await this.fetchImpl(this.url(path), {
        method,
        headers: { Authorization: `Bearer ${this.token}`, ...(json ? { "Content-Type": "application/json" } : {}) },
        body: json ? JSON.stringify(body) : body,
        signal: ctrl ? ctrl.signal : undefined,
        cache: "no-store",
      });
      let doc = null;
      try { doc = await res.json(); } catch { doc = null; }
      if (!res.ok) {
        const err = (doc && doc.error) || {};
        throw new ApiError(res.status, err.code || `http_${res.status}`, err.message || `HTTP ${res.status}`);
      }
      return doc;
    } finally {
      if (timer) clearTimeout(timer);
    }
  }

  async blob(path) {
    const res = await this.fetchImpl(this.url(path), { headers: { Authorization: `Bearer ${this.token}` }, cache: "no-store" });
    if (!res.ok) throw new ApiError(res.status, `http_${res.status}`, `could not load ${path} (HTTP ${res.status})`);
    return res.blob();
  }

  session() { return this.request("GET", ""); }
  anchorPlan(worldFromCam16, arSession) {
    return this.request("POST", "/plan", { world_from_cam: worldFromCam16, ...(arSession ? { ar_session: arSession } : {}) });
  }
  /** The user's "this is the subject" (the centre of the screen from this pose): the server triangulates the marks. */
  markSubject(worldFromCam16, arSession) {
    return this.request("POST", "/subject", { world_from_cam: worldFromCam16, ...(arSession ? { ar_session: arSession } : {}) });
  }
  clearSubject() { return this.request("DELETE", "/subject"); }
  guidance(body) { return this.request("POST", "/guidance", body, { timeoutMs: 4000 }); }
  startRecommendation(options = {}) { return this.request("POST", "/recommendation", options); }
  job(jobId) { return this.request("GET", `/jobs/${encodeURIComponent(jobId)}`); }
  recommendation() { return this.request("GET", "/recommendation"); }
  claimPhone(phone, takeOver = false) { return this.request("POST", "/phone", { phone, take_over: takeOver }); }
  startArSession(arSession) { return this.request("POST", "/ar-sessions", { ar_session: arSession }); }
  reanchor(arSession, how, worldFromCam16) {
    return this.request("POST", `/ar-sessions/${encodeURIComponent(arSession)}/reanchor`, { how, world_from_cam: worldFromCam16 });
  }
  /** A relocalization photo (multipart, like a view); answers within seconds, so it is sent now, not queued. */
  async relocalizePhoto(arSession, blob, meta, { timeoutMs = 30000 } = {}) {
    const form = new FormData();
    form.append("meta", JSON.stringify(meta));
    form.append("image", blob, "relocalize.jpg");
    return this.request("POST", `/ar-sessions/${encodeURIComponent(arSession)}/photos`, form, { timeoutMs });
  }
  viewsUrl() { return this.url("/views"); }
  finalUrl() { return this.url("/final"); }
}

/** The job id in a 202 reply (issue 8: {"job_id", "job"}). */
export function jobIdOf(reply) {
  if (!reply) return null;
  return reply.job_id || (reply.job && reply.job.id) || reply.id || null;
}

export const JOB_DONE = new Set(["done", "succeeded", "finished", "completed"]);
export const JOB_FAILED = new Set(["failed", "cancelled", "canceled", "error"]);
