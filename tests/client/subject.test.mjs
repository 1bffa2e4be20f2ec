// "Mark the subject" on the phone, end to end: headless Chromium (playwright-core, /usr/bin/chromium) with iwer as
// the XR device, against a real `vantage serve --http` on 127.0.0.1, as e2e.test.mjs does (its own file, so that
// e2e.test.mjs keeps its four long tests). The user points the centre of the screen at the subject and taps
// "Mark subject": the app sends its viewer pose to POST /sessions/<id>/subject and the HUD confirms it.
import test from "node:test";
import assert from "node:assert/strict";
import fs from "node:fs";
import path from "node:path";
import { createRequire } from "node:module";
import { ROOT, phoneDeviceScript, createSession, serverForTest } from "./server_helpers.mjs";

const require = createRequire(import.meta.url);
const CHROMIUM = process.env.CHROMIUM_PATH || "/usr/bin/chromium";
const OUT = path.resolve(process.env.VANTAGE_E2E_OUT || path.join(ROOT, "out/client-e2e"));
const PLAN = { subject_distance_m: 3.5, side_m: 0.8, width_px: 1050 };

let playwright = null;
try { playwright = require("playwright-core"); } catch { playwright = null; }
const skip = !fs.existsSync(CHROMIUM) ? `no Chromium at ${CHROMIUM}` : !playwright ? "playwright-core is not installed (npm ci)" : false;

test("Mark subject: the button sends the viewer pose to the server and the HUD confirms it", { skip, timeout: 3 * 60 * 1000 }, async (t) => {
  fs.mkdirSync(OUT, { recursive: true });
  let browser;
  const { base } = await serverForTest(t, "vantage-e2e-subject-", async () => {
    if (browser) await browser.close().catch(() => {});
  });
  const { created, auth, getSession, pair } = await createSession(base, PLAN);
  browser = await playwright.chromium.launch({
    executablePath: CHROMIUM,
    args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
      "--disable-quic", "--no-first-run", "--disable-sync", "--disable-dev-shm-usage"],
  });
  const context = await browser.newContext({ viewport: { width: 640, height: 480 }, deviceScaleFactor: 1, hasTouch: true });
  await context.addInitScript({ path: require.resolve("iwer/build/iwer.min.js") });
  await context.addInitScript({ content: phoneDeviceScript(2 * Math.atan(120 / 288)) });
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
