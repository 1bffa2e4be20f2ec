import test from "node:test";
import assert from "node:assert/strict";
import { toArray16, cameraCenter, intrinsicsFromProjection, frameSizeForViewport, snapshotView, packViewMeta,
  guidanceBody, newIdempotencyKey } from "../../android_client/js/pose.js";

// A WebXR-like view: camera 1 m right, 1.5 m up, turned 90 degrees left about +y (column-major world_from_cam).
const c = Math.cos(Math.PI / 2), s = Math.sin(Math.PI / 2);
const worldFromCam = new Float32Array([c, 0, -s, 0, 0, 1, 0, 0, s, 0, c, 0, 1, 1.5, 0, 1]);
const f = 1 / Math.tan(Math.PI / 6);  // 60 degree vertical fov
const projection = new Float32Array([f / 1.5, 0, 0, 0, 0, f, 0, 0, 0.02, -0.04, -1.0002, -1, 0, 0, -0.2, 0]);

test("snapshot keeps world_from_cam exactly as WebXR gives it, column-major", () => {
  const snap = snapshotView({ transform: { matrix: worldFromCam }, projectionMatrix: projection },
    { x: 0, y: 0, width: 960, height: 640 });
  assert.deepEqual(snap.world_from_cam, Array.from(worldFromCam));
  assert.deepEqual(snap.projection, Array.from(projection));
  assert.deepEqual(snap.viewport, { x: 0, y: 0, width: 960, height: 640 });
  // the translation sits in elements 12..14 (column-major), not in 3, 7, 11
  assert.deepEqual(cameraCenter(snap.world_from_cam), [1, 1.5, 0]);
  assert.ok(snap.world_from_cam.every((v) => typeof v === "number"));
  assert.equal(JSON.parse(JSON.stringify(snap)).world_from_cam[12], 1);
});

test("view meta carries pose, projection, viewport, size, timestamp and key", () => {
  const snap = snapshotView({ transform: { matrix: worldFromCam }, projectionMatrix: projection }, { x: 0, y: 0, width: 960, height: 640 });
  const meta = packViewMeta(snap, { width: 480, height: 320 }, { timestamp: 12.5, idempotencyKey: "abc" });
  assert.deepEqual(Object.keys(meta).sort(), ["height", "idempotency_key", "projection", "timestamp", "viewport", "width", "world_from_cam"]);
  assert.equal(meta.width, 480);
  assert.equal(meta.height, 320);
  assert.equal(meta.timestamp, 12.5);
  assert.equal(meta.idempotency_key, "abc");
  assert.equal(meta.world_from_cam.length, 16);
  // degraded mode: no pose at all
  const bare = packViewMeta(null, { width: 640, height: 480 }, { idempotencyKey: "k", source: "getUserMedia" });
  assert.equal(bare.world_from_cam, undefined);
  assert.equal(bare.source, "getUserMedia");
  assert.throws(() => packViewMeta(snap, { width: 0, height: 10 }));
});

test("bad matrices are refused", () => {
  assert.throws(() => toArray16([1, 2, 3]), /16 numbers/);
  assert.throws(() => toArray16(new Array(16).fill(NaN)), /non-finite/);
  assert.throws(() => toArray16(null));
});

test("intrinsics follow the DESIGN.md projection formula", () => {
  const K = intrinsicsFromProjection(projection, 480, 320);
  assert.ok(Math.abs(K.fx - (f / 1.5) * 240) < 1e-3);
  assert.ok(Math.abs(K.fy - f * 160) < 1e-3);
  assert.ok(Math.abs(K.cx - (1 - 0.02) * 240) < 1e-3);
  assert.ok(Math.abs(K.cy - (1 - 0.04) * 160) < 1e-3);
});

test("frame size keeps the viewport aspect", () => {
  assert.deepEqual(frameSizeForViewport({ width: 1920, height: 1080 }, 320), { width: 320, height: 180 });
  assert.deepEqual(frameSizeForViewport({ width: 640, height: 480 }, 320), { width: 320, height: 240 });
  assert.deepEqual(frameSizeForViewport({ width: 200, height: 100 }, 320), { width: 200, height: 100 });
  assert.deepEqual(frameSizeForViewport({ width: 1080, height: 2340 }, 1280), { width: 591, height: 1280 });
});

test("guidance body is exactly world_from_cam and mode", () => {
  const snap = { world_from_cam: Array.from(worldFromCam), projection: Array.from(projection), viewport: null };
  assert.deepEqual(guidanceBody(snap, "capture"), { world_from_cam: Array.from(worldFromCam), mode: "capture" });
  assert.equal(guidanceBody(snap, "final").mode, "final");
  assert.throws(() => guidanceBody(snap, "other"));
});

test("idempotency keys are unique", () => {
  const keys = new Set(Array.from({ length: 200 }, () => newIdempotencyKey()));
  assert.equal(keys.size, 200);
  const k = newIdempotencyKey({ getRandomValues: (b) => b.fill(171) });
  assert.equal(k, "ab".repeat(16));
});
