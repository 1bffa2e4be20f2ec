// End to end: headless Chromium (playwright-core, /usr/bin/chromium) with iwer as the synthetic XR device,
// against a real `vantage serve --http` on 127.0.0.1. A simulated person follows the instructions on the
// screen through the capture plan and then to the recommended pose; the camera frames come from the
// project's synthetic scene (scene_helper.py) for each pose. Screenshots of each stage go to
// $VANTAGE_E2E_OUT (default out/client-e2e/); the path is printed.
import test from "node:test";
import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import fs from "node:fs";
import path from "node:path";
import readline from "node:readline";
import { createRequire } from "node:module";
import { PY, ROOT, phoneDeviceScript, createSession, serverForTest, sleep } from "./server_helpers.mjs";

const require = createRequire(import.meta.url);
const CHROMIUM = process.env.CHROMIUM_PATH || "/usr/bin/chromium";
const OUT = path.resolve(process.env.VANTAGE_E2E_OUT || path.join(ROOT, "out/client-e2e"));
const FRAME = 320;  // photo width: 320x240 frames keep the recommendation quick
const VIEWPORT = { width: 640, height: 480 };
const FOVY = 2 * Math.atan(120 / 288);  // the synthetic scene's phone-like camera (f = 0.9 W at 4:3)
const PLAN = { subject_distance_m: 3.5, side_m: 0.8, width_px: 1050 };  // ceil((1050*0.8/(80*3.5))^2) = 9 views
const log = (...a) => console.error("[e2e]", ...a);

const haveChromium = fs.existsSync(CHROMIUM);
let playwright = null;
try { playwright = require("playwright-core"); } catch { playwright = null; }
const skip = !haveChromium ? `no Chromium at ${CHROMIUM}` : !playwright ? "playwright-core is not installed (npm ci)" : false;



/** The Python helper that renders the synthetic scene and converts poses with guidance.frames. */
class SceneHelper {
  constructor() {
    this.proc = spawn(PY, [path.join(ROOT, "tests/client/scene_helper.py")], { cwd: ROOT, stdio: ["pipe", "pipe", "inherit"],
      env: { ...process.env, PYTHONPATH: [ROOT, process.env.PYTHONPATH].filter(Boolean).join(path.delimiter) } });
    this.next = 1;
    this.waiting = new Map();
    this.ready = new Promise((resolve, reject) => { this._ready = resolve; this.proc.on("exit", (c) => reject(new Error(`scene helper exited ${c}`))); });
    readline.createInterface({ input: this.proc.stdout }).on("line", (line) => {
      const msg = JSON.parse(line);
      if (msg.ready) { this._ready(msg); return; }
      const w = this.waiting.get(msg.id);
      this.waiting.delete(msg.id);
      if (w) msg.error ? w.reject(new Error(msg.error)) : w.resolve(msg);
    });
  }
  request(req) {
    const id = this.next++;
    return new Promise((resolve, reject) => {
      this.waiting.set(id, { resolve, reject });
      this.proc.stdin.write(JSON.stringify({ ...req, id }) + "\n");
    });
  }
  close() { this.proc.stdin.end(); }
}

// ---------- the simulated person and the pose maths (phone convention: y up, camera looks down -z) ----------

function quatMul(a, b) {
  const [ax, ay, az, aw] = a, [bx, by, bz, bw] = b;
  return [aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
    aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz];
}
const axisQuat = (axis, rad) => { const s = Math.sin(rad / 2); return [axis[0] * s, axis[1] * s, axis[2] * s, Math.cos(rad / 2)]; };

/** world_from_cam (column-major 16) of a position and quaternion [x, y, z, w]. */
function matrixOf(p, q) {
  const [x, y, z, w] = q;
  return [1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w), 0,
    2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w), 0,
    2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y), 0,
    p[0], p[1], p[2], 1];
}

function rotationAngleDeg(a, b) {
  // angle of R_a^T R_b from the trace; a, b column-major 4x4
  let tr = 0;
  for (let i = 0; i < 3; i++) for (let k = 0; k < 3; k++) tr += a[i * 4 + k] * b[i * 4 + k];
  return (Math.acos(Math.min(1, Math.max(-1, (tr - 1) / 2))) * 180) / Math.PI;
}
const dist3 = (a, b) => Math.hypot(a[12] - b[12], a[13] - b[13], a[14] - b[14]);

class Person {
  constructor(seed = 1) { this.p = [0, 0, 0]; this.yaw = 0; this.pitch = 0; this.roll = 0; this.s = seed; }
  rand() { this.s = (this.s * 1103515245 + 12345) % 2147483648; return this.s / 2147483648; }
  quat() {
    const qy = axisQuat([0, 1, 0], this.yaw), qx = axisQuat([1, 0, 0], this.pitch), qz = axisQuat([0, 0, 1], this.roll);
    return quatMul(quatMul(qy, qx), qz);
  }
  matrix() { return matrixOf(this.p, this.quat()); }
  /** Do what the screen says, as a person would: roughly the amount, in the person's frame. */
  apply(action, amount, unit) {
    // an ordinary person: 80-100 % of the amount (the coach then asks for what is left)
    const k = 0.8 + 0.2 * this.rand();
    const m = unit === "cm" ? (amount / 100) * k : 0;
    const r = unit === "deg" ? ((amount * Math.PI) / 180) * k : 0;
    const right = [Math.cos(this.yaw), 0, -Math.sin(this.yaw)], fwd = [-Math.sin(this.yaw), 0, -Math.cos(this.yaw)];
    const add = (v, s) => { for (let i = 0; i < 3; i++) this.p[i] += v[i] * s; };
    switch (action) {
      case "move_right": add(right, m); break;
      case "move_left": add(right, -m); break;
      case "move_forward": add(fwd, m); break;
      case "move_back": add(fwd, -m); break;
      case "move_up": this.p[1] += m; break;
      case "move_down": this.p[1] -= m; break;
      case "turn_left": this.yaw += r; break;
      case "turn_right": this.yaw -= r; break;
      case "tilt_up": this.pitch += r; break;
      case "tilt_down": this.pitch -= r; break;
      case "roll_left": this.roll += r; break;
      case "roll_right": this.roll -= r; break;
      default: return false;
    }
    return true;
  }
}

// iwer's device starts at (0, 1.6, 0) and its 'local' space is the pose the session starts in, so the person keeps
// the pose in that local frame (what the app sees) and the device gets it 1.6 m up.
const EYE_HEIGHT = 1.6;

async function pushPose(page, person) {
  const q = person.quat();
  await page.evaluate(([p, q, h]) => {
    const d = window.__xrDevice;
    d.position.set(p[0], p[1] + h, p[2]);
    d.quaternion.set(q[0], q[1], q[2], q[3]);
  }, [person.p, q, EYE_HEIGHT]);
}

function readInstruction(page) {
  return page.evaluate(() => {
    const el = document.getElementById("instruction");
    return { action: el.dataset.action, amount: Number(el.dataset.amount), unit: el.dataset.unit, tone: el.dataset.tone,
      seq: Number(el.dataset.seq || 0), sentAt: Number(el.dataset.sentAt || 0), text: document.getElementById("instruction-text").textContent,
      mode: document.body.dataset.mode, now: performance.now() };
  });
}

/**
 * Follow the on-screen instructions until `done()`, as a person would: read the instruction, make the movement
 * smoothly over about a third of a second, stop, and look again once guidance computed after the stop is shown.
 */
async function follow(page, person, { done, timeoutMs, settleMs = 350, onMove = () => {} }) {
  const t0 = Date.now();
  let movedAt = -Infinity;
  let moves = 0;
  const trace = [];
  while (Date.now() - t0 < timeoutMs) {
    if (await done()) return moves;
    const ins = await readInstruction(page);
    const from = { p: [...person.p], yaw: person.yaw, pitch: person.pitch, roll: person.roll };
    if (ins.sentAt > movedAt + settleMs && person.apply(ins.action, ins.amount, ins.unit)) {
      const to = { p: [...person.p], yaw: person.yaw, pitch: person.pitch, roll: person.roll };
      const steps = 8;
      for (let i = 1; i <= steps; i++) {
        const a = i / steps, lerp = (x, y) => x + (y - x) * a;
        person.p = from.p.map((v, k) => lerp(v, to.p[k]));
        person.yaw = lerp(from.yaw, to.yaw); person.pitch = lerp(from.pitch, to.pitch); person.roll = lerp(from.roll, to.roll);
        await pushPose(page, person);
        await onMove(ins, moves);
        await sleep(40);
      }
      movedAt = (await readInstruction(page)).now;
      moves += 1;
      trace.push(`${ins.text} [${ins.action} ${ins.amount}${ins.unit}]`);
      if (trace.length > 25) trace.shift();
    }
    await sleep(50);
  }
  const st = await page.evaluate(() => { const S = window.__vantage; return JSON.stringify({ mode: S.mode, pending: S.pending,
    autoBlockSeq: String(S.autoBlockSeq), guidanceSeq: S.guidanceSeq, captureRequest: S.captureRequest, captureBusy: S.captureBusy,
    coverage: S.coverage, lastInstr: S.lastInstr }); });
  await page.screenshot({ path: path.join(OUT, "failed.png") }).catch(() => {});
  throw new Error(`the instructions did not get there within ${timeoutMs} ms (last: ${(await readInstruction(page)).text});\n` +
    `moves: ${trace.join(" | ")}\napp state ${st}`);
}



test("phone client end to end: capture plan, recommendation, final photo", { skip, timeout: 20 * 60 * 1000 }, async (t) => {
  fs.mkdirSync(OUT, { recursive: true });
  console.log(`# screenshots: ${OUT}`);
  const helper = new SceneHelper();
  let browser;
  const { base, server } = await serverForTest(t, "vantage-e2e-", async () => {
    if (browser) await browser.close().catch(() => {});
    helper.close();
  });
  await helper.ready;

  // A session with a small plan, as the dashboard would create it.
  const { created, auth, getSession, pair } = await createSession(base, PLAN);
  const pairUrl = `${base}${pair.pathname}${pair.search}${pair.search ? "&" : "?"}frame=${FRAME}${pair.hash}`;
  log("pairing", pairUrl.replace(/token=[^&]+/, "token=…"));

  browser = await playwright.chromium.launch({
    executablePath: CHROMIUM,
    args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
      "--disable-quic", "--no-first-run", "--disable-sync", "--disable-dev-shm-usage"],
  });
  const context = await browser.newContext({ viewport: VIEWPORT, deviceScaleFactor: 1, hasTouch: true });
  await context.addInitScript({ path: require.resolve("iwer/build/iwer.min.js") });
  await context.addInitScript({ content: phoneDeviceScript(FOVY) });
  await context.exposeFunction("__vantageTestCamera", async (req) => (await helper.request({ op: "render", ...req })).jpeg);
  const page = await context.newPage();
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
  const shot = async (name) => { await page.screenshot({ path: path.join(OUT, `${name}.png`) }); log("screenshot", name); };

  await page.goto(pairUrl);
  await page.waitForFunction(() => !document.getElementById("start-ar").disabled, null, { timeout: 20000 });
  assert.ok(!page.url().includes(created.token), "the token is cleaned from the address bar");
  await shot("01-intro");
  const person = new Person(7);
  await pushPose(page, person);
  await page.click("#start-ar");
  await page.waitForFunction(() => document.body.dataset.mode === "capture", null, { timeout: 20000 });
  await page.waitForFunction(() => Number(document.getElementById("progress").dataset.total) > 0, null, { timeout: 20000 });
  const total = Number(await page.getAttribute("#progress", "data-total"));
  log("plan views", total);
  await page.waitForFunction(() => document.getElementById("instruction").dataset.seq !== "", null, { timeout: 20000 });
  await shot("02-capture-start");
  // The app reads the device pose exactly as WebXR gives it.
  {
    const probe = new Person(3);
    probe.p = [0.1, 0.2, 0.3]; probe.yaw = 0.2; probe.pitch = 0.1;
    await pushPose(page, probe);
    await sleep(300);
    const seen = await page.evaluate(() => window.__vantage.latest.world_from_cam);
    const want = probe.matrix();
    const off = Math.max(...want.map((x, i) => Math.abs(x - seen[i])));
    assert.ok(off < 1e-5, `the app sees ${JSON.stringify(seen)} for the device pose ${JSON.stringify(want)}`);
    await pushPose(page, person);
    await sleep(300);
  }

  // Capture: walk the plan by the instructions; the app captures by itself when the server says so.
  const held = [];  // every pose the device was put in, to match the uploaded views against
  held.push(person.matrix());
  let shotMid = false;
  const tCapture = Date.now();
  await follow(page, person, {
    timeoutMs: 240000,
    done: async () => {
      const p = await page.evaluate(() => ({ done: Number(document.getElementById("progress").dataset.done), views: Number(document.getElementById("progress").dataset.views),
        pending: window.__vantage.pending.view }));
      if (!shotMid && p.done >= Math.ceil(total / 2)) { shotMid = true; await shot("03-capture-half"); }
      return p.done >= total && p.pending === 0;
    },
    onMove: async () => { held.push(person.matrix()); },
  });
  log(`capture took ${((Date.now() - tCapture) / 1000).toFixed(1)} s`);
  await shot("04-capture-done");

  // Every view reached the server with the pose the device had when it was taken, and its photo shows that pose.
  const state = await getSession();
  assert.equal(state.coverage.total, total);
  assert.equal(state.coverage.done.length, total, "every plan cell is covered");
  assert.ok(state.views.length >= total, `${state.views.length} views for ${total} cells`);
  for (const v of state.views) {
    const m = v.world_from_cam;
    assert.equal(m.length, 16);
    const offs = held.map((h) => Math.max(...h.map((x, i) => Math.abs(x - m[i]))));
    const best = Math.min(...offs);
    if (best >= 1e-5) log("sent", JSON.stringify(m.map((x) => +x.toFixed(4))), "\nnearest held", JSON.stringify(held[offs.indexOf(best)].map((x) => +x.toFixed(4))));
    assert.ok(best < 1e-5, `view ${v.id} was sent with a pose the device never had (off by ${best})`);
    const cv = (await helper.request({ op: "cam_from_world", world_from_cam: m })).cam_from_world;
    const R = [0, 1, 2].map((i) => [0, 1, 2].map((k) => cv[i][k]));
    const C = [0, 1, 2].map((k) => -(R[0][k] * cv[0][3] + R[1][k] * cv[1][3] + R[2][k] * cv[2][3]));
    assert.ok(Math.hypot(C[0] - m[12], C[1] - m[13], C[2] - m[14]) < 1e-5, "OpenCV camera centre = WebXR translation");
    assert.ok(Math.abs(R[2][0] + m[8]) < 1e-5 && Math.abs(R[2][1] + m[9]) < 1e-5 && Math.abs(R[2][2] + m[10]) < 1e-5,
      "OpenCV +z = WebXR -z (viewing direction)");
    assert.ok(v.width === FRAME && v.height === FRAME * 3 / 4, `view size ${v.width}x${v.height}`);
  }
  const img = await fetch(`${base}${state.views[0].image_url}`, { headers: auth });
  assert.equal(img.status, 200);
  const bytes = Buffer.from(await img.arrayBuffer());
  assert.ok(bytes[0] === 0xff && bytes[1] === 0xd8, "the photo is a JPEG");
  const projection = await page.evaluate(() => window.__vantage.latest.projection);
  const check = await helper.request({ op: "compare", jpeg: bytes.toString("base64"), world_from_cam: state.views[0].world_from_cam,
    projection, width: state.views[0].width, height: state.views[0].height });
  assert.ok(check.psnr > 25, `the first photo matches a render of its pose (PSNR ${check.psnr})`);

  // Recommendation.
  await page.click("#find-best");
  await page.waitForFunction(() => document.getElementById("job").dataset.state === "running" || document.body.dataset.mode === "final",
    null, { timeout: 60000 });
  await shot("05-recommending");
  const tRec = Date.now();
  await page.waitForFunction(() => ["final", "keep"].includes(document.body.dataset.mode) || document.getElementById("job").dataset.state === "failed",
    null, { timeout: 10 * 60 * 1000, polling: 500 });
  const jobState = await page.getAttribute("#job", "data-state");
  assert.notEqual(jobState, "failed", `the recommendation failed: ${await page.textContent("#job-text")}\n${server.lines.slice(-30).join("\n")}`);
  log(`recommendation took ${((Date.now() - tRec) / 1000).toFixed(1)} s`);
  const rec = (await getSession()).recommendation;
  // issue 13: the decision may come out either way on this scene; guidance leads to rec.target in both cases
  // (keep_photo: back to the kept photo's pose; move: the recommended pose, as best)
  const keep = rec && rec.decision === "keep_photo";
  const target = rec && ((rec.target && rec.target.ar_world_from_cam) || (rec.best && rec.best.ar_world_from_cam));
  assert.ok(target, "the recommendation has a target pose in the phone's frame");
  log(`decision: ${rec.decision}${keep ? ` (photo ${rec.keep.index + 1}, ${rec.keep.name})` : ""}`);
  await page.waitForFunction(() => !document.getElementById("decision").hidden, null, { timeout: 20000 });
  const said = await page.textContent("#decision-text");
  if (keep) {
    assert.equal(await page.evaluate(() => document.body.dataset.mode), "keep");
    assert.ok(said.includes(`Your photo ${rec.keep.index + 1} is already the best view found`), `the phone says: ${said}`);
    assert.equal(await page.isVisible("#guide-back"), true, "the phone offers to guide back to the kept photo");
    await shot("06a-keep-photo");
    await page.click("#guide-back");
    await page.waitForFunction(() => document.body.dataset.mode === "final", null, { timeout: 20000 });
  } else {
    assert.ok(!/already the best view/.test(said), `a move, but the phone says: ${said}`);
    assert.equal(await page.isVisible("#guide-back"), false);
  }
  await page.waitForFunction(() => document.getElementById("instruction").dataset.seq !== "" && document.body.dataset.mode === "final", null, { timeout: 20000 });
  await page.waitForFunction(() => !document.getElementById("preview").hidden && document.getElementById("preview").naturalWidth > 0, null, { timeout: 20000 });
  await shot("06-final-guidance");

  // Final: walk to the recommended pose by the instructions until the app takes the final photo.
  let shotNear = false;
  await follow(page, person, {
    timeoutMs: 180000,
    done: async () => {
      const mode = await page.evaluate(() => document.body.dataset.mode);
      if (!shotNear && mode === "final" && (await readInstruction(page)).tone === "aligned") { shotNear = true; await shot("07-final-aligned"); }
      return mode === "done";
    },
  });
  await page.waitForFunction(() => document.getElementById("result-final").naturalWidth > 0, null, { timeout: 10000 });
  await shot("08-done");
  const fin = (await getSession()).final;
  assert.ok(fin && fin.world_from_cam, "the final photo is on the server with its pose");
  const dPos = dist3(fin.world_from_cam, target), dAng = rotationAngleDeg(fin.world_from_cam, target);
  log(`final photo: ${(dPos * 100).toFixed(1)} cm and ${dAng.toFixed(2)} deg from the ${keep ? "kept photo's" : "recommended"} pose`);
  assert.ok(dPos <= 0.075 && dAng <= 4.5, `the final photo is at the target pose (${dPos} m, ${dAng} deg)`);
  if (keep) assert.match(await page.textContent("#result-text"), new RegExp(`of your photo ${rec.keep.index + 1}'s pose`));
  const finalImg = await fetch(`${base}${fin.image_url}`, { headers: auth });
  assert.equal(finalImg.status, 200);

  // Portrait too.
  await page.setViewportSize({ width: 400, height: 760 });
  await sleep(300);
  await shot("09-done-portrait");
  assert.deepEqual(errors.filter((e) => !/favicon|service worker/i.test(e)), [], "no errors in the page");
});

test("photo mode without AR (degraded, labelled), and the app shell loads offline", { skip, timeout: 5 * 60 * 1000 }, async (t) => {
  let browser;
  const { base, server } = await serverForTest(t, "vantage-e2e-photo-", async () => {
    if (browser) await browser.close().catch(() => {});
  });
  const { created, auth, pair } = await createSession(base, PLAN);
  browser = await playwright.chromium.launch({
    executablePath: CHROMIUM,
    // Chromium's fake camera stands in for the phone's; no XR device is injected, so AR is unavailable
    args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
      "--disable-quic", "--no-first-run", "--disable-sync", "--disable-dev-shm-usage",
      "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream"],
  });
  const context = await browser.newContext({ viewport: { width: 400, height: 760 }, permissions: ["camera"] });
  const page = await context.newPage();
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  await page.goto(`${base}${pair.pathname}${pair.search}${pair.hash}`);
  await page.waitForSelector("#start-photo:not([hidden])", { timeout: 20000 });
  const checks = await page.textContent("#checks");
  assert.match(checks, /cannot start AR|no WebXR/, "the page says AR is unavailable");
  assert.equal(await page.isDisabled("#start-ar"), true);
  await page.screenshot({ path: path.join(OUT, "10-photo-mode-intro.png") });
  await page.click("#start-photo");
  await page.waitForFunction(() => document.body.dataset.mode === "photo" && document.getElementById("video").videoWidth > 0, null, { timeout: 20000 });
  assert.match(await page.textContent("#banner"), /Degraded mode: photos without AR poses/);
  for (let i = 0; i < 2; i++) {
    await page.click("#shutter");
    await page.waitForFunction((n) => Number(document.getElementById("progress").dataset.views) >= n, i + 1, { timeout: 20000 });
  }
  await page.screenshot({ path: path.join(OUT, "11-photo-mode.png") });
  const state = await (await fetch(`${base}/api/v1/sessions/${created.id}`, { headers: auth })).json();
  assert.equal(state.views.length, 2);
  for (const v of state.views) assert.equal(v.world_from_cam, null, "photo-mode views carry no pose");

  // The service worker keeps the shell: offline, the page still opens (and says the server is unreachable).
  await page.evaluate(() => navigator.serviceWorker.ready);
  await page.reload();
  await page.evaluate(() => navigator.serviceWorker.ready);
  await context.setOffline(true);
  await page.goto(`${base}${pair.pathname}${pair.search}`);
  await page.waitForSelector("#intro h1", { timeout: 10000 });
  assert.equal(await page.textContent("#intro h1"), "Vantage");
  await page.waitForFunction(() => /did not answer/.test(document.getElementById("checks").textContent), null, { timeout: 20000 });
  await page.screenshot({ path: path.join(OUT, "12-offline-shell.png") });
  assert.deepEqual(errors, []);
});

// ---------- relocalization (issue 15): a new AR session has a new world origin ----------

/** a @ b for column-major 4x4 matrices. */
function mul4(a, b) {
  const out = new Array(16).fill(0);
  for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) for (let k = 0; k < 4; k++) out[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
  return out;
}
const IDENTITY = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];

test("a new AR session is relocalized: exit and re-enter, a reload mid-capture, a new session after the recommendation",
  { skip, timeout: 20 * 60 * 1000 }, async (t) => {
  fs.mkdirSync(OUT, { recursive: true });
  const helper = new SceneHelper();
  let browser;
  const { base, server } = await serverForTest(t, "vantage-e2e-reloc-", async () => {
    if (browser) await browser.close().catch(() => {});
    helper.close();
  });
  const ready = await helper.ready;
  // the subject in the person's (true AR) world: the synthetic world is y-down, z-forward (scene_helper.py)
  const subjectAt = [ready.subject_world_syn[0], -ready.subject_world_syn[1], -ready.subject_world_syn[2]];
  const { created, auth, getSession, pair } = await createSession(base, PLAN);
  const pairUrl = `${base}${pair.pathname}${pair.search}${pair.search ? "&" : "?"}frame=${FRAME}${pair.hash}`;
  browser = await playwright.chromium.launch({
    executablePath: CHROMIUM,
    args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
      "--disable-quic", "--no-first-run", "--disable-sync", "--disable-dev-shm-usage"],
  });
  const context = await browser.newContext({ viewport: VIEWPORT, deviceScaleFactor: 1, hasTouch: true });
  await context.addInitScript({ path: require.resolve("iwer/build/iwer.min.js") });
  await context.addInitScript({ content: phoneDeviceScript(FOVY) });
  // The AR session's 'local' origin is where the phone was when it started (iwer does as ARCore does); the
  // camera shows the scene from the phone's true pose: the session's origin (in the first session's frame) @ its pose.
  let origin = IDENTITY;
  const origins = {};  // AR session id -> its origin in the first session's frame
  await context.exposeFunction("__vantageTestCamera", async (req) =>
    (await helper.request({ op: "render", ...req, world_from_cam: mul4(origin, req.world_from_cam) })).jpeg);
  const page = await context.newPage();
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  const shot = async (name) => { await page.screenshot({ path: path.join(OUT, `${name}.png`) }); log("screenshot", name); };
  const person = new Person(11);
  const progress = () => page.evaluate(() => ({ done: Number(document.getElementById("progress").dataset.done),
    pending: window.__vantage.pending.view, mode: document.body.dataset.mode }));

  async function startAR(label) {
    await page.waitForFunction(() => !document.getElementById("start-ar").disabled, null, { timeout: 20000 });
    origin = person.matrix();  // (ARCore: the new session's origin is the phone's pose, gravity-aligned)
    await pushPose(page, person);
    await sleep(200);
    await page.click("#start-ar");
    await page.waitForFunction(() => ["capture", "relocalize", "final", "keep"].includes(document.body.dataset.mode), null, { timeout: 20000 });
    const id = await page.evaluate(() => window.__vantage.arSession);
    origins[id] = origin;
    log(`${label}: AR session ${id}, mode ${await page.evaluate(() => document.body.dataset.mode)}`);
    return id;
  }
  async function relocalize(label, leaveModes) {
    await page.waitForFunction(() => document.body.dataset.mode === "relocalize", null, { timeout: 20000 });
    // the screen says "Point the phone at the subject and hold still": the person turns to it (from where they stand)
    const d = [0, 1, 2].map((k) => subjectAt[k] - person.p[k]);
    person.yaw = Math.atan2(-d[0], -d[2]);
    person.pitch = Math.atan2(d[1], Math.hypot(d[0], d[2]));
    await pushPose(page, person);
    await shot(`20-relocalize-${label}`);
    const t0 = Date.now();
    try {
      await follow(page, person, { timeoutMs: 120000, done: async () => leaveModes.includes((await progress()).mode) });
    } catch (err) {
      const said = await page.textContent("#banner").catch(() => "");
      throw new Error(`${err.message}\nbanner: ${said}\nserver:\n${server.lines.slice(-25).join("\n")}`);
    }
    log(`${label}: relocalized in ${((Date.now() - t0) / 1000).toFixed(1)} s`);
  }
  async function captureUntil(n) {
    await follow(page, person, { timeoutMs: 240000, done: async () => { const p = await progress(); return p.done >= n && p.pending === 0; } });
  }
  /** Leave the plan: somewhere 0.5-1 m away, turned 10-20 degrees, the phone level (a new session's origin). */
  function wander(dx, dz, yawDeg) {
    person.p[0] += dx; person.p[2] += dz; person.yaw += (yawDeg * Math.PI) / 180; person.pitch = 0; person.roll = 0;
  }

  await page.goto(pairUrl);
  const first = await startAR("first session");
  await page.waitForFunction(() => Number(document.getElementById("progress").dataset.total) > 0, null, { timeout: 20000 });
  const total = Number(await page.getAttribute("#progress", "data-total"));
  await captureUntil(3);

  // 1. Exit and re-enter AR 0.75 m to the right, turned 15 degrees
  await page.click("#exit");
  await page.waitForFunction(() => document.body.dataset.mode === "intro", null, { timeout: 10000 });
  wander(0.75, 0.0, 15);
  await startAR("re-entered");
  await relocalize("re-entered", ["capture"]);
  await captureUntil(6);

  // 2. A reload mid-capture, then Start AR 0.6 m to the left and 0.3 m back, turned 12 degrees the other way
  wander(-0.6, 0.3, -12);
  await page.reload();
  await startAR("after a reload");
  await relocalize("reload", ["capture"]);
  await captureUntil(total);
  await shot("21-capture-done-after-relocalization");

  const state = await getSession();
  const cells = state.plan.cells.map((c) => c.ar_world_from_cam);
  const worst = { d: 0, a: 0 };
  for (const v of state.views) {
    if (v.ar_session === first) continue;
    const o = origins[v.ar_session];
    assert.ok(o && v.ar_session_world_from_cam, `view ${v.id} from an AR session the test did not start`);
    const truePose = mul4(o, v.ar_session_world_from_cam);
    const near = cells.map((c) => [dist3(c, truePose), rotationAngleDeg(c, truePose), c]).sort((a, b) => a[0] - b[0])[0];
    worst.d = Math.max(worst.d, near[0]); worst.a = Math.max(worst.a, near[1]);
    // where the miss comes from: the registration (the server's scene-frame pose vs the truth) or the phone's place
    // when the photo was taken (the server's scene-frame pose vs the cell, what guidance saw)
    const seen = v.world_from_cam;
    const reg = await (await fetch(`${base}/api/v1/sessions/${created.id}/ar-sessions/${v.ar_session}`, { headers: auth })).json();
    log(`view ${v.id.slice(0, 8)}: ${(near[0] * 100).toFixed(1)} cm / ${near[1].toFixed(2)} deg from its cell; registration off by `
      + `${(dist3(seen, truePose) * 100).toFixed(1)} cm (expected ${(100 * (reg.registration_error_m ?? NaN)).toFixed(1)} cm; `
      + `right/up/back ${[0, 1, 2].map((k) => (100 * [0, 1, 2].reduce((acc, j) => acc + truePose[4 * k + j] * (seen[12 + j] - truePose[12 + j]), 0)).toFixed(1)).join("/")}), `
      + `guidance saw ${(dist3(near[2], seen) * 100).toFixed(1)} cm`);
    assert.ok(near[0] <= 0.05 && near[1] <= 3, `a photo after relocalization is ${(near[0] * 100).toFixed(1)} cm / ${near[1].toFixed(2)} deg from its cell`);
  }
  log(`photos after relocalization: at most ${(worst.d * 100).toFixed(1)} cm and ${worst.a.toFixed(2)} deg from their cells (original frame)`);
  assert.equal(state.coverage.done.length, total);

  // 3. The recommendation, then a new AR session (the phone came back later) for the final photo
  await page.click("#find-best");
  await page.waitForFunction(() => ["final", "keep"].includes(document.body.dataset.mode) || document.getElementById("job").dataset.state === "failed",
    null, { timeout: 10 * 60 * 1000, polling: 500 });
  assert.notEqual(await page.getAttribute("#job", "data-state"), "failed", await page.textContent("#job-text"));
  const rec = (await getSession()).recommendation;
  const target = (rec.target && rec.target.ar_world_from_cam) || rec.best.ar_world_from_cam;
  await page.click("#exit");
  await page.waitForFunction(() => document.body.dataset.mode === "intro", null, { timeout: 10000 });
  wander(-0.5, 0.2, -18);
  await startAR("after the recommendation");
  await relocalize("final", ["final", "keep"]);
  if ((await progress()).mode === "keep") await page.click("#guide-back");
  await page.waitForFunction(() => document.body.dataset.mode === "final", null, { timeout: 20000 });
  await follow(page, person, { timeoutMs: 180000, done: async () => (await progress()).mode === "done" });
  await shot("22-final-after-relocalization");
  const fin = (await getSession()).final;
  const truth = mul4(origins[fin.ar_session], fin.ar_session_world_from_cam);
  const dPos = dist3(truth, target), dAng = rotationAngleDeg(truth, target);
  log(`final photo after relocalization: ${(dPos * 100).toFixed(1)} cm and ${dAng.toFixed(2)} deg from the true target`);
  assert.ok(dPos <= 0.05 && dAng <= 3, `the final photo is at the true target (${dPos} m, ${dAng} deg)`);
  assert.deepEqual(errors, [], "no errors in the page");
});

test("one phone guides at a time (the other may take over), and a reload while offline recovers by itself",
  { skip, timeout: 5 * 60 * 1000 }, async (t) => {
  const helper = new SceneHelper();
  let browser;
  const { base, server } = await serverForTest(t, "vantage-e2e-phones-", async () => {
    if (browser) await browser.close().catch(() => {});
    helper.close();
  });
  await helper.ready;
  const { pair } = await createSession(base, PLAN);
  const pairUrl = `${base}${pair.pathname}${pair.search}${pair.search ? "&" : "?"}frame=${FRAME}${pair.hash}`;
  browser = await playwright.chromium.launch({
    executablePath: CHROMIUM,
    args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
      "--disable-quic", "--no-first-run", "--disable-sync", "--disable-dev-shm-usage"],
  });
  async function phone(name) {
    const context = await browser.newContext({ viewport: VIEWPORT, deviceScaleFactor: 1, hasTouch: true });
    await context.addInitScript({ path: require.resolve("iwer/build/iwer.min.js") });
    await context.addInitScript({ content: phoneDeviceScript(FOVY) });
    await context.exposeFunction("__vantageTestCamera", async (req) => (await helper.request({ op: "render", ...req })).jpeg);
    const page = await context.newPage();
    page.on("pageerror", (e) => log(name, "page error", String(e)));
    await page.goto(pairUrl);
    return { context, page };
  }
  const a = await phone("A");
  await a.page.waitForFunction(() => !document.getElementById("start-ar").disabled, null, { timeout: 20000 });
  const pa = new Person(3);
  await pushPose(a.page, pa);
  await a.page.click("#start-ar");
  await a.page.waitForFunction(() => document.body.dataset.mode === "capture" && document.getElementById("instruction").dataset.seq !== "",
    null, { timeout: 20000 });

  // a second phone on the same link is told, and cannot guide until it takes over
  const b = await phone("B");
  await b.page.waitForSelector("#take-over:not([hidden])", { timeout: 20000 });
  assert.match(await b.page.textContent("#checks"), /Another phone is guiding this session/);
  assert.equal(await b.page.isDisabled("#start-ar"), true);
  await b.page.screenshot({ path: path.join(OUT, "30-second-phone.png") });
  await b.page.click("#take-over");
  await b.page.waitForFunction(() => !document.getElementById("start-ar").disabled, null, { timeout: 20000 });
  const pb = new Person(5);
  pb.p = [0.3, 0.1, 0.4];  // somewhere else than phone A
  await pushPose(b.page, pb);
  await b.page.click("#start-ar");
  await b.page.waitForFunction(() => document.body.dataset.mode === "capture" && document.getElementById("instruction").dataset.seq !== "",
    null, { timeout: 20000 });
  await a.page.waitForFunction(() => /Another phone took over/.test(document.getElementById("instruction-text").textContent), null, { timeout: 20000 });
  // phone B's guidance is its own: the distance it is told does not jump while phone A keeps moving
  const seen = [];
  for (let i = 0; i < 12; i++) {
    pa.p[0] += (i % 2 ? 1 : -1) * 0.5;
    await pushPose(a.page, pa);
    await sleep(150);
    seen.push(await b.page.evaluate(() => window.__vantage.lastInstr && window.__vantage.lastInstr.position_error_m));
  }
  const spread = Math.max(...seen) - Math.min(...seen);
  log(`phone B's distance to its next cell over 2 s while phone A moved: ${seen.map((x) => (x * 100).toFixed(1)).join(" ")} cm`);
  assert.ok(spread < 0.02, `phone B's guidance jumps by ${spread} m`);

  // offline: a reload shows the offline state with a retry button, and recovers by itself when the server answers
  await b.page.evaluate(() => navigator.serviceWorker.ready);
  await b.page.click("#exit");
  await b.page.reload();
  await b.page.waitForFunction(() => !document.getElementById("start-ar").disabled, null, { timeout: 20000 });
  await b.page.evaluate(() => navigator.serviceWorker.ready);
  await b.context.setOffline(true);
  await b.page.reload();
  await b.page.waitForFunction(() => /Offline: the server did not answer/.test(document.getElementById("checks").textContent), null, { timeout: 20000 });
  assert.equal(await b.page.isVisible("#retry"), true, "a retry button while offline");
  await b.page.screenshot({ path: path.join(OUT, "31-offline.png") });
  await b.page.click("#retry");  // retrying while still offline: still offline, still a retry button
  await sleep(500);
  assert.match(await b.page.textContent("#checks"), /Offline: the server did not answer/);
  assert.equal(await b.page.isVisible("#retry"), true);
  await b.context.setOffline(false);  // and back: the page goes on by itself
  await b.page.waitForFunction(() => !document.getElementById("start-ar").disabled && !/Offline/.test(document.getElementById("checks").textContent),
    null, { timeout: 20000 });
  assert.equal(await b.page.isVisible("#retry"), false);
  await b.page.screenshot({ path: path.join(OUT, "32-back-online.png") });
});
