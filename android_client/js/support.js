// What this phone and page can do, with messages a person can act on.

/**
 * env: {isSecureContext, xr (navigator.xr or undefined), protocol, hostname, port, mediaDevices}.
 * -> {ar: bool, degraded: bool, problems: [{code, message}]}; ar means immersive-ar can start.
 */
export async function checkSupport(env) {
  const problems = [];
  let ar = false;
  if (!env.isSecureContext) {
    const port = env.port ? `:${env.port}` : "";
    problems.push({
      code: "insecure",
      message: `This page is not a secure context (${env.protocol}//${env.hostname}${port}), so the browser blocks AR and the camera. ` +
        `Open the pairing link over HTTPS: install the server's certificate from /ca.crt (or proceed past the certificate warning), ` +
        `or connect the phone by USB, run "adb reverse tcp:PORT tcp:PORT" and open http://localhost:PORT.`,
    });
  } else if (!env.xr || typeof env.xr.isSessionSupported !== "function") {
    problems.push({
      code: "no-webxr",
      message: "This browser has no WebXR. Use Chrome on an ARCore-supported Android phone (with Google Play Services for AR installed).",
    });
  } else {
    try {
      ar = Boolean(await env.xr.isSessionSupported("immersive-ar"));
    } catch (err) {
      ar = false;
    }
    if (!ar) {
      problems.push({
        code: "no-ar",
        message: "This phone or browser cannot start AR (immersive-ar). Check that the phone is on the ARCore supported-devices list " +
          "and that Google Play Services for AR is installed and up to date.",
      });
    }
  }
  const degraded = Boolean(env.isSecureContext && env.mediaDevices && typeof env.mediaDevices.getUserMedia === "function");
  if (!ar && !degraded && env.isSecureContext) {
    problems.push({ code: "no-camera", message: "This browser gives no camera access either (getUserMedia is missing)." });
  }
  return { ar, degraded, problems };
}

/**
 * The session id, token and API base from the pairing URL. The token arrives once (query or fragment) and is then
 * kept in storage so reloads of the bare /client/ page keep working; the URL is cleaned of it.
 * Accepts ?session=ID&token=T (also s/sid/id and t), in the query or in the #fragment.
 */
export function parsePairing(href, storage = null) {
  const url = new URL(href);
  const params = new URLSearchParams(url.search);
  const frag = new URLSearchParams(url.hash.replace(/^#/, ""));
  const pick = (names) => {
    for (const n of names) {
      if (params.get(n)) return params.get(n);
      if (frag.get(n)) return frag.get(n);
    }
    return null;
  };
  let sessionId = pick(["session", "session_id", "sid", "s", "id"]);
  let token = pick(["token", "t"]);
  let fromUrl = Boolean(sessionId && token);
  if (storage) {
    if (fromUrl) {
      storage.setItem("vantage.pairing", JSON.stringify({ sessionId, token }));
    } else {
      try {
        const saved = JSON.parse(storage.getItem("vantage.pairing") || "null");
        if (saved && (!sessionId || saved.sessionId === sessionId)) ({ sessionId, token } = saved);
      } catch { /* ignore a damaged entry */ }
    }
  }
  const clean = new URL(url.href);
  for (const n of ["token", "t"]) clean.searchParams.delete(n);
  clean.hash = "";
  const apiBase = `${url.origin}/api/v1`;
  return { sessionId, token, apiBase, cleanUrl: clean.href, fromUrl };
}
