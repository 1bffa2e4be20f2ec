// Service worker: the app shell loads offline; the API is never cached (uploads wait in IndexedDB instead).
const VERSION = "vantage-client-1";
const SHELL = [
  "./", "./index.html", "./app.css", "./manifest.webmanifest",
  "./js/app.js", "./js/api.js", "./js/camera.js", "./js/instructions.js", "./js/pose.js", "./js/queue.js", "./js/support.js",
  "./icons/icon.svg", "./icons/icon-192.png", "./icons/icon-512.png", "./icons/icon-maskable-512.png",
];

self.addEventListener("install", (event) => {
  event.waitUntil(caches.open(VERSION).then((c) => c.addAll(SHELL)).then(() => self.skipWaiting()));
});

self.addEventListener("activate", (event) => {
  event.waitUntil(caches.keys()
    .then((keys) => Promise.all(keys.filter((k) => k !== VERSION).map((k) => caches.delete(k))))
    .then(() => self.clients.claim()));
});

self.addEventListener("fetch", (event) => {
  const url = new URL(event.request.url);
  if (event.request.method !== "GET" || url.origin !== self.location.origin) return;
  const scope = new URL(self.registration.scope);
  if (!url.pathname.startsWith(scope.pathname)) return;  // /api/... and the dashboard go straight to the network
  // Network first (a fresh shell when the server is there), the cache when it is not.
  event.respondWith(fetch(event.request).then((res) => {
    if (res.ok) {
      const copy = res.clone();
      caches.open(VERSION).then((c) => c.put(event.request, copy));
    }
    return res;
  }).catch(() => caches.match(event.request, { ignoreSearch: true })
    .then((hit) => hit || caches.match("./index.html"))));
});
