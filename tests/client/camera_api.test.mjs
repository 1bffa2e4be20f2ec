import test from "node:test";
import assert from "node:assert/strict";
import { flipRows, base64ToBlob, testCamera } from "../../android_client/js/camera.js";
import { Api, ApiError, jobIdOf, JOB_DONE, JOB_FAILED } from "../../android_client/js/api.js";

test("WebGL pixel rows are flipped to top-down", () => {
  // 2x3 image, RGBA; row r has value r in every byte
  const rgba = new Uint8Array(2 * 3 * 4);
  for (let r = 0; r < 3; r++) rgba.fill(r, r * 8, (r + 1) * 8);
  const out = flipRows(rgba, 2, 3);
  assert.deepEqual(Array.from(out.subarray(0, 8)), new Array(8).fill(2));
  assert.deepEqual(Array.from(out.subarray(16, 24)), new Array(8).fill(0));
  assert.deepEqual(Array.from(flipRows(out, 2, 3)), Array.from(rgba));
});

test("the test camera turns the injected base64 JPEG into a Blob of the asked size", async () => {
  const seen = [];
  const cam = testCamera({ __vantageTestCamera: async (req) => { seen.push(req); return Buffer.from([0xff, 0xd8, 0xff, 0xd9]).toString("base64"); } });
  const snap = { world_from_cam: new Array(16).fill(0), projection: new Array(16).fill(1), viewport: { x: 0, y: 0, width: 640, height: 480 } };
  const f = await cam.frame(snap, { width: 320, height: 240 });
  assert.equal(f.blob.size, 4);
  assert.equal(f.blob.type, "image/jpeg");
  assert.deepEqual([f.width, f.height], [320, 240]);
  assert.deepEqual(Object.keys(seen[0]).sort(), ["height", "projection", "width", "world_from_cam"]);
  assert.equal(testCamera({}), null);
  assert.equal((await base64ToBlob("AAEC").arrayBuffer()).byteLength, 3);
});

test("the API client sends the bearer token and surfaces the server's error body", async () => {
  const calls = [];
  const fetchImpl = async (url, init) => {
    calls.push({ url, init });
    if (url.endsWith("/guidance")) return new Response(JSON.stringify({ error: { code: "rate_limited", message: "slow down" } }), { status: 429 });
    return new Response(JSON.stringify({ job_id: "j1", job: { id: "j1", state: "queued" } }), { status: 202 });
  };
  const api = new Api({ apiBase: "http://h/api/v1", sessionId: "s 1", token: "tok", fetchImpl });
  const reply = await api.startRecommendation({});
  assert.equal(jobIdOf(reply), "j1");
  assert.equal(calls[0].url, "http://h/api/v1/sessions/s%201/recommendation");
  assert.equal(calls[0].init.headers.Authorization, "Bearer tok");
  assert.equal(calls[0].init.method, "POST");
  await assert.rejects(api.guidance({ world_from_cam: [], mode: "capture" }), (e) => e instanceof ApiError && e.status === 429 && e.code === "rate_limited" && e.message === "slow down");
  assert.equal(jobIdOf(null), null);
  assert.ok(JOB_DONE.has("done") && JOB_FAILED.has("failed") && JOB_FAILED.has("cancelled"));
});
