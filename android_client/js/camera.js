// Photo sources. In AR with `camera-access`: XRWebGLBinding.getCameraImage -> framebuffer -> pixels -> JPEG.
// Outside AR (degraded): getUserMedia video frames, no pose. For the end-to-end test: a camera the test
// injects as window.__vantageTestCamera({world_from_cam, projection, width, height}) -> base64 JPEG.

/** WebGL rows run bottom-up; images top-down. Returns a new array. */
export function flipRows(rgba, width, height) {
  const row = width * 4;
  const out = new Uint8ClampedArray(rgba.length);
  for (let y = 0; y < height; y++) out.set(rgba.subarray((height - 1 - y) * row, (height - y) * row), y * row);
  return out;
}

/** Read the XR camera image of `view` into RGBA pixels (top-down). Must run inside the XR frame callback. */
export function readXRCameraPixels(gl, binding, view, restoreFramebuffer) {
  const cam = view.camera;
  if (!cam || !binding) return null;
  const texture = binding.getCameraImage(cam);
  if (!texture) return null;
  const width = cam.width, height = cam.height;
  const fb = gl.createFramebuffer();
  gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
  gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, texture, 0);
  let pixels = null;
  if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) === gl.FRAMEBUFFER_COMPLETE) {
    pixels = new Uint8Array(width * height * 4);
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
  }
  gl.bindFramebuffer(gl.FRAMEBUFFER, restoreFramebuffer || null);
  gl.deleteFramebuffer(fb);
  return pixels ? { width, height, rgba: flipRows(pixels, width, height) } : null;
}

/** RGBA pixels -> JPEG Blob through a canvas. */
export async function pixelsToJpeg({ width, height, rgba }, quality = 0.92) {
  const canvas = typeof OffscreenCanvas === "function" ? new OffscreenCanvas(width, height) : Object.assign(document.createElement("canvas"), { width, height });
  const ctx = canvas.getContext("2d");
  ctx.putImageData(new ImageData(new Uint8ClampedArray(rgba.buffer, rgba.byteOffset, rgba.length), width, height), 0, 0);
  if (canvas.convertToBlob) return canvas.convertToBlob({ type: "image/jpeg", quality });
  return new Promise((resolve) => canvas.toBlob(resolve, "image/jpeg", quality));
}

/** A video element's current frame -> JPEG Blob. */
export async function videoFrameToJpeg(video, maxSide = 1600, quality = 0.92) {
  const s = Math.min(1, maxSide / Math.max(video.videoWidth, video.videoHeight));
  const width = Math.round(video.videoWidth * s), height = Math.round(video.videoHeight * s);
  const canvas = Object.assign(document.createElement("canvas"), { width, height });
  canvas.getContext("2d").drawImage(video, 0, 0, width, height);
  const blob = await new Promise((resolve) => canvas.toBlob(resolve, "image/jpeg", quality));
  return { blob, width, height };
}

/** base64 -> Blob. */
export function base64ToBlob(b64, type = "image/jpeg") {
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Blob([bytes], { type });
}

/** The test camera, when the test injected one. */
export function testCamera(win = globalThis) {
  const fn = win && win.__vantageTestCamera;
  if (typeof fn !== "function") return null;
  return {
    kind: "test",
    async frame(snapshot, size) {
      const b64 = await fn({ world_from_cam: snapshot.world_from_cam, projection: snapshot.projection,
        width: size.width, height: size.height });
      return { blob: base64ToBlob(b64), width: size.width, height: size.height };
    },
  };
}
