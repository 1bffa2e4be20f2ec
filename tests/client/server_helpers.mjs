// What the browser tests share: a free loopback port, a real `vantage serve --http` and waiting until it answers,
// and the synthetic phone (iwer) they put in the page.
import { spawn } from "node:child_process";
import fs from "node:fs";
import net from "node:net";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";

export const ROOT = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../..");
export const PY = process.env.VANTAGE_PYTHON || (fs.existsSync(path.join(ROOT, ".venv/bin/python")) ? path.join(ROOT, ".venv/bin/python") : "python3");

export const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

export function freePort() {
  return new Promise((resolve, reject) => {
    const srv = net.createServer();
    srv.listen(0, "127.0.0.1", () => { const { port } = srv.address(); srv.close(() => resolve(port)); });
    srv.on("error", reject);
  });
}

export async function waitHttp(url, proc, timeoutMs = 60000) {
  const t0 = Date.now();
  while (Date.now() - t0 < timeoutMs) {
    if (proc.exitCode !== null) throw new Error(`the server exited with ${proc.exitCode}`);
    try { const r = await fetch(url); if (r.ok) return; } catch { /* not up yet */ }
    await sleep(200);
  }
  throw new Error(`the server did not answer ${url} within ${timeoutMs} ms`);
}

/** `vantage serve --http` on 127.0.0.1:port with its data in dataDir; ``lines`` keeps its last 200 lines of output. */
export function startServer(port, dataDir) {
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

/** A server for one test: its own data folder (``prefix``) and free port, up and answering when this returns.
 * When the test ends, ``cleanup`` runs first (close the browser, a scene helper), then the server stops and its
 * folder goes. A server that does not come up fails the test with its last lines of output. */
export async function serverForTest(t, prefix, cleanup = async () => {}) {
  const dataDir = fs.mkdtempSync(path.join(os.tmpdir(), prefix));
  const port = await freePort();
  const server = startServer(port, dataDir);
  t.after(async () => {
    await cleanup();
    server.proc.kill("SIGTERM");
    await new Promise((r) => (server.proc.exitCode !== null ? r() : server.proc.on("exit", r)));
    fs.rmSync(dataDir, { recursive: true, force: true });
  });
  const base = `http://127.0.0.1:${port}`;
  try {
    await waitHttp(`${base}/api/v1/health`, server.proc);
  } catch (err) {
    throw new Error(`${err.message}\n${server.lines.join("\n")}`);
  }
  return { base, dataDir, server };
}

/** A session made as the dashboard makes one: the server's reply, the phone's auth header, a reader of the
 * session's state and the pairing URL. */
export async function createSession(base, plan) {
  const created = await (await fetch(`${base}/api/v1/sessions`, { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(plan) })).json();
  if (!(created.id && created.token && created.pair_url)) throw new Error(`no session: ${JSON.stringify(created)}`);
  const auth = { Authorization: `Bearer ${created.token}` };
  const getSession = async () => (await fetch(`${base}/api/v1/sessions/${created.id}`, { headers: auth })).json();
  return { created, auth, getSession, pair: new URL(created.pair_url) };
}

/** The page script that installs iwer's synthetic Android phone (one camera, immersive-ar, a DOM overlay). */
export const phoneDeviceScript = (fovy) => `
  (() => {
    const config = {
      name: "Synthetic Android phone (ARCore-like)", controllerConfig: undefined,
      supportedSessionModes: ["inline", "immersive-ar"],
      supportedFeatures: ["viewer", "local", "local-floor", "unbounded", "dom-overlay", "hit-test", "anchors"],
      supportedFrameRates: [30, 60], isSystemKeyboardSupported: false, internalNominalFrameRate: 30,
      environmentBlendModes: { "immersive-ar": "alpha-blend" }, interactionMode: "screen-space",
      userAgent: navigator.userAgent,
    };
    // one camera, no eye offset (ipd 0), as on a phone
    const device = new IWER.XRDevice(config, { stereoEnabled: false, ipd: 0, fovy: ${fovy} });
    device.installRuntime({ forceInstall: true });
    window.__xrDevice = device;
  })();`;
