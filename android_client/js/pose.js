// Pose packing: what the phone sends is exactly what WebXR gives it (DESIGN.md: the phone's
// OpenGL-style world_from_cam, column-major 16 numbers, plus the projection matrix and viewport).
// The one conversion to OpenCV happens on the server (guidance/frames.py), never here.

/** Copy a 4x4 column-major matrix (Float32Array, Array, DOMMatrix-like) into 16 plain finite numbers. */
export function toArray16(matrix, name = "matrix") {
  if (matrix == null || typeof matrix.length !== "number" || matrix.length !== 16) {
    throw new TypeError(`${name} must have 16 numbers`);
  }
  const out = Array.from(matrix, Number);
  if (!out.every(Number.isFinite)) throw new TypeError(`${name} has a non-finite number`);
  return out;
}

/** Camera centre of a world_from_cam column-major matrix: its translation column (elements 12..14). */
export function cameraCenter(worldFromCam16) {
  return [worldFromCam16[12], worldFromCam16[13], worldFromCam16[14]];
}

/**
 * Intrinsics from a WebXR projection matrix for a w x h image (DESIGN.md formula; the server does the same).
 * Only for display and sanity checks: the client sends the projection itself.
 */
export function intrinsicsFromProjection(projection16, width, height) {
  const p = toArray16(projection16, "projection");
  return {
    fx: (p[0] * width) / 2,
    fy: (p[5] * height) / 2,
    cx: ((1 - p[8]) * width) / 2,
    cy: ((1 + p[9]) * height) / 2,
  };
}

/** The size of the photo to take for a viewport: same aspect, longest side at most maxSide pixels. */
export function frameSizeForViewport(viewport, maxSide = 1280) {
  const w = Math.max(1, viewport.width | 0);
  const h = Math.max(1, viewport.height | 0);
  const s = Math.min(1, maxSide / Math.max(w, h));
  return { width: Math.max(1, Math.round(w * s)), height: Math.max(1, Math.round(h * s)) };
}

/**
 * Snapshot of one XR view: the arguments are the WebXR objects (or plain look-alikes in tests).
 * `view.transform.matrix` is world_from_cam (column-major) in the reference space the pose was asked in.
 */
export function snapshotView(view, viewport) {
  return {
    world_from_cam: toArray16(view.transform.matrix, "world_from_cam"),
    projection: toArray16(view.projectionMatrix, "projection"),
    viewport: viewport
      ? { x: viewport.x | 0, y: viewport.y | 0, width: viewport.width | 0, height: viewport.height | 0 }
      : null,
  };
}

/** The `meta` JSON of a view / final upload (issue 8): pose as the phone gave it, intrinsics, image size. */
export function packViewMeta(snapshot, image, { timestamp, idempotencyKey, source } = {}) {
  if (!image || !(image.width > 0) || !(image.height > 0)) throw new TypeError("image width and height must be positive");
  const meta = {
    width: image.width | 0,
    height: image.height | 0,
    timestamp: Number.isFinite(timestamp) ? timestamp : Date.now() / 1000,
  };
  if (snapshot) {
    meta.world_from_cam = toArray16(snapshot.world_from_cam, "world_from_cam");
    meta.projection = toArray16(snapshot.projection, "projection");
    if (snapshot.viewport) meta.viewport = { ...snapshot.viewport };
  }
  if (snapshot && snapshot.ar_session) meta.ar_session = String(snapshot.ar_session);  // which AR world the pose is in
  if (idempotencyKey) meta.idempotency_key = String(idempotencyKey);
  if (source) meta.source = source;
  return meta;
}

/** The body of POST /guidance. */
export function guidanceBody(snapshot, mode) {
  if (mode !== "capture" && mode !== "final") throw new TypeError(`mode must be "capture" or "final", not ${mode}`);
  const body = { world_from_cam: toArray16(snapshot.world_from_cam, "world_from_cam"), mode };
  if (snapshot.ar_session) body.ar_session = String(snapshot.ar_session);
  return body;
}

/** A fresh idempotency key (random 128 bits as hex), from crypto.getRandomValues when there is one. */
export function newIdempotencyKey(cryptoImpl = globalThis.crypto) {
  if (cryptoImpl && typeof cryptoImpl.randomUUID === "function") return cryptoImpl.randomUUID();
  const bytes = new Uint8Array(16);
  if (cryptoImpl && typeof cryptoImpl.getRandomValues === "function") cryptoImpl.getRandomValues(bytes);
  else for (let i = 0; i < 16; i++) bytes[i] = Math.floor(Math.random() * 256);
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}
