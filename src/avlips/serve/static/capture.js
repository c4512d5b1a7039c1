// Microphone (AudioWorklet, 10 ms chunks) and camera (JPEG frames) capture for the avatar page.

/** Open the microphone; `onChunk(samples Float32Array, receivedMs)` for each 10 ms chunk. Resolves to
 * {ctx, rate, inputLatencyMs, track, stop}. `rate`: null for the device's own (the server resamples). */
export async function openMicrophone(onChunk, { rate = null, chunkMs = 10 } = {}) {
  const stream = await navigator.mediaDevices.getUserMedia({
    audio: { echoCancellation: false, noiseSuppression: false, autoGainControl: false, channelCount: 1 },
  });
  const track = stream.getAudioTracks()[0];
  const ctx = new AudioContext(rate ? { sampleRate: rate, latencyHint: "interactive" } : { latencyHint: "interactive" });
  await ctx.audioWorklet.addModule(new URL("./worklet.js", import.meta.url));
  const source = ctx.createMediaStreamSource(stream);
  const chunk = Math.max(1, Math.round((ctx.sampleRate * chunkMs) / 1000));
  const node = new AudioWorkletNode(ctx, "avlips-chunks", { processorOptions: { chunk }, numberOfOutputs: 0 });
  node.port.onmessage = (e) => onChunk(e.data, performance.now());
  source.connect(node);
  if (ctx.state !== "running") await ctx.resume();
  const settings = track.getSettings ? track.getSettings() : {};
  return {
    ctx, rate: ctx.sampleRate, track,
    // what the browser says the capture itself takes (before the samples reach the page), in ms
    inputLatencyMs: typeof settings.latency === "number" ? settings.latency * 1000 : 0,
    stop() { stream.getTracks().forEach((t) => t.stop()); ctx.close(); },
  };
}

/** Open the camera; `onFrame(jpegArrayBuffer, captureMs)` at most `fps` times a second. Resolves to
 * {fps, width, height, stop} or throws when there is no camera or it is refused. */
export async function openCamera(onFrame, { fps = 25, width = 360, height = 288, quality = 0.8 } = {}) {
  const stream = await navigator.mediaDevices.getUserMedia({ video: { width, height, frameRate: fps } });
  const track = stream.getVideoTracks()[0];
  const video = document.createElement("video");
  video.muted = true;
  video.playsInline = true;
  video.srcObject = stream;
  await video.play();
  const settings = track.getSettings();
  const rate = Math.min(fps, settings.frameRate || fps);
  const canvas = document.createElement("canvas");
  canvas.width = video.videoWidth;
  canvas.height = video.videoHeight;
  const ctx = canvas.getContext("2d");
  let busy = false, stopped = false, last = -Infinity;
  const grab = (captureMs) => {
    if (stopped || busy || captureMs - last < 1000 / rate - 2) return;
    busy = true;
    last = captureMs;
    ctx.drawImage(video, 0, 0);
    canvas.toBlob(async (blob) => {
      busy = false;
      if (blob && !stopped) onFrame(await blob.arrayBuffer(), captureMs);
    }, "image/jpeg", quality);
  };
  if ("requestVideoFrameCallback" in video) {
    const loop = (now, meta) => {
      grab(meta.captureTime || now);  // a camera frame's capture time where the browser gives it
      if (!stopped) video.requestVideoFrameCallback(loop);
    };
    video.requestVideoFrameCallback(loop);
  } else {
    const timer = setInterval(() => grab(performance.now()), 1000 / rate);
    stream.addEventListener("inactive", () => clearInterval(timer));
  }
  return {
    fps: rate, width: canvas.width, height: canvas.height, track,
    stop() { stopped = true; stream.getTracks().forEach((t) => t.stop()); },
  };
}
