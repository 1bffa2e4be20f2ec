import test from "node:test";
import assert from "node:assert/strict";
import { checkSupport, parsePairing } from "../../android_client/js/support.js";

const xr = (supported) => ({ isSessionSupported: async (mode) => mode === "immersive-ar" && supported });
const media = { getUserMedia: async () => ({}) };

test("insecure page explains HTTPS trust and adb reverse", async () => {
  const r = await checkSupport({ isSecureContext: false, xr: undefined, protocol: "http:", hostname: "192.168.1.5", port: "8443" });
  assert.equal(r.ar, false);
  assert.equal(r.degraded, false);
  assert.equal(r.problems[0].code, "insecure");
  assert.match(r.problems[0].message, /ca\.crt/);
  assert.match(r.problems[0].message, /adb reverse/);
  assert.match(r.problems[0].message, /192\.168\.1\.5:8443/);
});

test("no WebXR / no AR / AR", async () => {
  const none = await checkSupport({ isSecureContext: true, xr: undefined, mediaDevices: media });
  assert.equal(none.problems[0].code, "no-webxr");
  assert.equal(none.degraded, true);
  const noAr = await checkSupport({ isSecureContext: true, xr: xr(false), mediaDevices: media });
  assert.equal(noAr.ar, false);
  assert.equal(noAr.problems[0].code, "no-ar");
  assert.match(noAr.problems[0].message, /ARCore/);
  const ok = await checkSupport({ isSecureContext: true, xr: xr(true), mediaDevices: media });
  assert.equal(ok.ar, true);
  assert.deepEqual(ok.problems, []);
  const throws = await checkSupport({ isSecureContext: true, xr: { isSessionSupported: async () => { throw new Error("x"); } } });
  assert.equal(throws.ar, false);
  assert.deepEqual(throws.problems.map((p) => p.code), ["no-ar", "no-camera"]);
});

class MemStorage { constructor() { this.m = new Map(); } getItem(k) { return this.m.has(k) ? this.m.get(k) : null; } setItem(k, v) { this.m.set(k, String(v)); } }

test("pairing from the query, kept for reloads, token cleaned from the URL", () => {
  const st = new MemStorage();
  const p = parsePairing("https://10.0.0.2:8443/client/?session=abc&token=secret", st);
  assert.equal(p.sessionId, "abc");
  assert.equal(p.token, "secret");
  assert.equal(p.apiBase, "https://10.0.0.2:8443/api/v1");
  assert.equal(p.fromUrl, true);
  assert.ok(!p.cleanUrl.includes("secret"));
  const again = parsePairing("https://10.0.0.2:8443/client/?session=abc", st);
  assert.equal(again.token, "secret");
  const other = parsePairing("https://10.0.0.2:8443/client/?session=zzz", st);
  assert.equal(other.token, null);
  const frag = parsePairing("http://localhost:8000/client/#sid=q1&t=tok");
  assert.deepEqual([frag.sessionId, frag.token], ["q1", "tok"]);
});
