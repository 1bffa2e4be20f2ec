// "Mark the subject" on the phone, end to end: headless Chromium (playwright-core, /usr/bin/chromium) with iwer as
// the XR device, against a real `vantage serve --http` on 127.0.0.1, as e2e.test.mjs does (its own file, so that
// e2e.test.mjs keeps its four long tests). The user points the centre of the screen at the subject and taps
// "Mark subject": the app sends its viewer pose to POST /sessions/<id>/subject and the HUD confirms it.
import test from "node:test";
import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { createRequire } from "node:module";
import { freePort, waitHttp } from "./server_helpers.mjs";

const ROOT = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../..");
const require = createRequire(import.meta.url);
const CHROMIUM = process.env.CHROMIUM_PATH || "/usr/bin/chromium";
const PY = process.env.VANTAGE_PYTHON || (fs.existsSync(path.join(ROOT, ".venv/bin/python")) ? path.join(ROOT, ".venv/bin/python") : "python3");
const OUT = path.resolve(process.env.VANTAGE_E2E_OUT || path.join(ROOT, "out/client-e2e"));
const PLAN = { subject_distance_m: 3.5, side_m: 0.8, width_px: 1050 };

let playwright = null;
try { playwright = require("playwright-core"); } catch { playwright = null; }
const skip = !fs.existsSync(CHROMIUM) ? `no Chromium at ${CHROMIUM}` : !playwright ? "playwright-core is not installed (npm ci)" : false;

function startServer(port, dataDir) {
  const vantage = path.join(ROOT, ".venv/bin/vantage");
  const args = ["serve", "--http", "--host", "127.0.0.1", "--port", String(port), "--data", dataDir];
  const [cmd, argv] = process.env.VANTAGE_E2E_SERVE
    ? [PY, [process.env.VANTAGE_E2E_SERVE, String(port), dataDir]]  // development: a script that serves create_app
    : fs.existsSync(vantage) ? [vantage, args] : [PY, ["-m", "server", ...args]];
  const proc = spawn(cmd, argv, { cwd: ROOT, stdio: ["ignore", "pipe", "pipe"], env: { ...process.env, PYTHONUNBUFFERED: "1" } });
  const lines = [];
  const keep = (d) => { for (const l of String(d).split("\n")) if (l.trim()) { lines.push(l); if (lines.length > 200) lines.shift(); } };
  proc.stdout.on("data", keep);
  proc.stderr.on("data", keep);
  return { proc, lines };
}

// the phone of e2e.test.mjs: one camera, no eye offset, immersive-ar with a DOM overlay (no camera image: no photo
// is needed here, the app says so in its banner)
const DEVICE_SCRIPT = `
  (() => {
    const config = {
      name: "Synthetic Android phone (ARCore-like)", controllerConfig: undefined,
      supportedSessionModes: ["inline", "immersive-ar"],
      supportedFeatures: ["viewer", "local", "local-floor", "unbounded", "dom-overlay", "hit-test", "anchors"],
      supportedFrameRates: [30, 60], isSystemKeyboardSupported: false, internalNominalFrameRate: 30,
      environmentBlendModes: { "immersive-ar": "alpha-blend" }, interactionMode: "screen-space",
      userAgent: navigator.userAgent,
    };
    const device = new IWER.XRDevice(config, { stereoEnabled: false, ipd: 0, fovy: ${2 * Math.atan(120 / 288)} });
    device.installRuntime({ forceInstall: true });
    window.__xrDevice = device;
  })();`;

test("Mark subject: the button sends the viewer pose to the server and the HUD confirms it", { skip, timeout: 3 * 60 * 1000 }, async (t) => {
  fs.mkdirSync(OUT, { recursive: true });
  const dataDir = fs.mkdtempSync(path.join(os.tmpdir(), "vantage-e2e-subject-"));
  const port = await freePort();
  const server = startServer(port, dataDir);
  const base = `http://127.0.0.1:${port}`;
  let browser;
  t.after(async () => {
    if (browser) await browser.close().catch(() => {});
    server.proc.kill("SIGTERM");
    await new Promise((r) => (server.proc.exitCode !== null ? r() : server.proc.on("exit", r)));
    fs.rmSync(dataDir, { recursive: true, force: true });
  });
  try {
    await waitHttp(`${base}/api/v1/health`, server.proc);
  } catch (err) {
    throw new Error(`${err.message}\n${server.lines.join("\n")}`);
  }
  const created = await (await fetch(`${base}/api/v1/sessions`, { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(PLAN) })).json();
  assert.ok(created.id && created.token && created.pair_url, JSON.stringify(created));
  const auth = { Authorization: `Bearer ${created.token}` };
  const getSession = async () => (await fetch(`${base}/api/v1/sessions/${created.id}`, { headers: auth })).json();
  const pair = new URL(created.pair_url);
  browser = await playwright.chromium.launch({
    executablePath: CHROMIUM,
    args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
      "--disable-quic", "--no-first-run", "--disable-sync", "--disable-dev-shm-usage"],
  });
  const context = await browser.newContext({ viewport: { width: 640, height: 480 }, deviceScaleFactor: 1, hasTouch: true });
  await context.addInitScript({ path: require.resolve("iwer/build/iwer.min.js") });
  await context.addInitScript({ content: DEVICE_SCRIPT });
  const page = await context.newPage();
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });

  await page.goto(`${base}${pair.pathname}${pair.search}${pair.hash}`);
  await page.waitForFunction(() => !document.getElementById("start-ar").disabled, null, { timeout: 20000 });
  assert.equal(await page.isVisible("#mark-subject"), false, "no Mark subject button outside AR");
  await page.click("#start-ar");
  // in capture with a viewer pose (the app asks for guidance only once it has one)
  await page.waitForFunction(() => document.body.dataset.mode === "capture" && document.getElementById("instruction").dataset.seq !== "",
    null, { timeout: 20000 });
  assert.equal(await page.isVisible("#crosshair"), true, "a crosshair marks the centre of the screen");
  assert.equal(await page.isVisible("#clear-subject"), false, "nothing to clear before a mark");
  const apiBase = await page.evaluate(() => window.__vantage.api.apiBase);
  assert.equal(apiBase, `${base}/api/v1`, "the client's API prefix");

  await page.click("#mark-subject");
  await page.waitForFunction(() => /Subject marked/.test(document.getElementById("subject-text").textContent)
    || /Could not mark/.test(document.getElementById("banner").textContent), null, { timeout: 20000 });
  await page.screenshot({ path: path.join(OUT, "40-subject-marked.png") });
  const said = await page.textContent("#subject-text");
  assert.match(said, /^Subject marked \(1\)\. Mark it again from another spot to pin it down\.$/,
    `the HUD says "${said}", the banner "${await page.textContent("#banner")}"`);
  const state = await getSession();
  assert.equal(state.subject_marks, 1, `the session on the server: subject_marks ${JSON.stringify(state.subject_marks)}`);

  // after a mark, the small clear control clears them on the server
  assert.equal(await page.isVisible("#clear-subject"), true, "a clear control after a mark");
  await page.click("#clear-subject");
  await page.waitForFunction(() => document.getElementById("clear-subject").hidden, null, { timeout: 20000 });
  assert.equal((await getSession()).subject_marks, 0);
  assert.deepEqual(errors.filter((e) => !/favicon|service worker/i.test(e)), [], "no errors in the page");
});
