// The live avatar page: microphone (and camera) to the server, lips frames back, drawn at the display's rate.
import { audioMessage, videoMessage, helloMessage, decodeAsset, decodeBasis, KIND_BASIS, KIND_AVATAR } from "./protocol.js";
import { openMicrophone, openCamera } from "./capture.js";
import { Avatar, Curves } from "./avatar.js";

const params = new URLSearchParams(location.search);
const $ = (id) => document.getElementById(id);

// What the page measured, for people (the panel) and for tests (window.avlips).
const HIST_MS = 2000;
const state = {
  status: "idle", ready: null, stats: null, errors: [], notes: [],
  framesReceived: 0, drawn: 0, log: [], hist: new Uint32Array(HIST_MS + 1), histCamera: false,
  startedAt: null, auFrames: 0, cameraDelays: [],  // ms from a camera frame's capture to its sending (JPEG encoding included)
};
window.avlips = {
  state,
  /** Latency percentiles (ms) over every frame drawn so far, from the 1 ms histogram. */
  summary() {
    const n = state.hist.reduce((a, b) => a + b, 0);
    const q = (p) => {
      let c = 0;
      for (let i = 0; i <= HIST_MS; i++) { c += state.hist[i]; if (c >= p * n) return i; }
      return HIST_MS;
    };
    const mem = performance.memory ? performance.memory.usedJSHeapSize : null;
    const secs = state.startedAt ? (performance.now() - state.startedAt) / 1000 : 0;
    return { drawn: state.drawn, frames: state.framesReceived, p50: q(0.5), p99: q(0.99), max: q(1.0), n,
             seconds: secs, heap: mem, status: state.status, errors: state.errors.slice(), ready: state.ready,
             stats: state.stats, camera: state.histCamera, inputLatencyMs: mic ? mic.inputLatencyMs : null,
             rate: mic ? mic.rate : null, notes: state.notes.slice(), cameraFrames: videoSeq, auFrames: state.auFrames,
             cameraDelayMs: state.cameraDelays.length ? state.cameraDelays.slice().sort((a, b) => a - b)[state.cameraDelays.length >> 1] : null };
  },
};

// Audio chunks sent: [streamStart, streamEnd, capturedMs, rms] of the last few seconds, to time frames.
const chunks = [];
let sentSamples = 0, seq = 0, videoSeq = 0, lastVideoT = 0;
let ws = null, mic = null, cam = null, avatar = null, basis = null, avatarAsset = null;
let latest = null, drawnT = -1;
const curves = new Curves($("curves"), { series: 3 });
const auCurves = new Curves($("aus"), { series: 4 });

function setStatus(text) { state.status = text; $("status").textContent = text; }

/** The page-clock time (ms) at which the sample at stream time t (s) was captured.
 * A chunk reaches the page some time after its last sample was captured, and the audio thread hands chunks over in
 * bursts, so a chunk's arrival time alone would make a late chunk look freshly captured (and latency look shorter):
 * the stream's clock is the earliest arrival consistent with all recent chunks (the smallest arrival - stream time
 * over the last 2 s: long enough to span the bursts, short enough to follow a capture clock that drifts or drops
 * samples), less the capture latency the browser reports for the track. */
function captureTime(t) {
  if (!chunks.length) return null;
  let offset = Infinity;
  const last = chunks[chunks.length - 1][1];
  for (let i = chunks.length - 1; i >= 0 && chunks[i][1] > last - 2; i--) {
    offset = Math.min(offset, chunks[i][2] - chunks[i][1] * 1000);
  }
  return offset + t * 1000 - (mic ? mic.inputLatencyMs : 0);
}

function rmsAt(t) {
  for (let i = chunks.length - 1; i >= 0; i--) if (t >= chunks[i][0]) return chunks[i][3];
  return 0;
}

function onChunk(samples, receivedMs) {
  if (!ws || ws.readyState !== WebSocket.OPEN || !state.ready) return;  // the clock starts with the first chunk sent
  const start = sentSamples / mic.rate;
  sentSamples += samples.length;
  const end = sentSamples / mic.rate;
  let s = 0;
  for (let i = 0; i < samples.length; i++) s += samples[i] * samples[i];
  chunks.push([start, end, receivedMs, Math.sqrt(s / samples.length)]);
  if (chunks.length > 1500) chunks.splice(0, chunks.length - 1200);
  ws.send(audioMessage(samples, seq++, receivedMs));
}

function onCameraFrame(jpeg, capturedMs) {
  if (!ws || ws.readyState !== WebSocket.OPEN || !state.ready || !chunks.length) return;
  // the frame's time on the audio clock: when the sample captured with it was taken
  const t = (capturedMs - captureTime(0)) / 1000;
  if (!(t > lastVideoT + 1e-3)) return;  // times must increase
  lastVideoT = t;
  ws.send(videoMessage(jpeg, videoSeq++, t));
  if (state.cameraDelays.length < 5000) state.cameraDelays.push(performance.now() - capturedMs);
}

async function onBinary(buf) {
  const [kind, head, payload] = decodeAsset(buf);
  if (kind === KIND_BASIS) basis = decodeBasis(head, payload);
  if (kind === KIND_AVATAR) {
    const image = await createImageBitmap(new Blob([payload], { type: "image/" + head.format }));
    avatarAsset = { header: head, image };
  }
  if (basis && avatarAsset && !avatar) avatar = new Avatar($("avatar"), basis, avatarAsset);
}

function onText(msg) {
  switch (msg.type) {
    case "ready":
      state.ready = msg;
      $("info").textContent = `converter ${msg.converter}, mode ${msg.mode}, algorithmic latency ` +
        `${msg.algorithmic_latency_ms} ms (+ resampling ${msg.resampler_ms} ms)`;
      setStatus("live");
      state.startedAt = performance.now();
      break;
    case "frames": {
      const k = msg.times.length;
      state.framesReceived += k;
      for (let i = 0; i < k; i++) {
        curves.add(msg.times[i], msg.lips[i]);
        if (msg.au) {
          auCurves.add(msg.times[i], msg.au[i]);
          if (msg.au[i].some((v) => v !== 0)) state.auFrames++;  // AUs of a tracked face (0: speech alone)
        }
      }
      latest = { t: msg.times[k - 1], lips: msg.lips[k - 1], latency: msg.latency };
      break;
    }
    case "stats": state.stats = msg; break;
    case "note": state.notes.push(msg.message); break;
    case "error": state.errors.push(msg); setStatus(`error: ${msg.message}`); break;
    default: break;
  }
}

function frame() {
  if (avatar && latest && latest.t !== drawnT) {
    const change = avatar.draw(latest.lips);
    const now = performance.now();
    const cap = captureTime(latest.t);
    drawnT = latest.t;
    state.drawn++;
    if (cap !== null) {
      const e2e = now - cap;
      state.hist[Math.max(0, Math.min(HIST_MS, Math.round(e2e)))]++;
      if (state.log.length < 20000) state.log.push([latest.t, e2e, change, rmsAt(latest.t), latest.latency.processing_ms]);
      if (state.drawn % 15 === 0) {
        const s = window.avlips.summary();
        $("latency").textContent = `end-to-end (captured to drawn) ${e2e.toFixed(0)} ms; median ${s.p50} ms, ` +
          `99th percentile ${s.p99} ms over ${s.n} frames; server processing ` +
          `${latest.latency.processing_ms.toFixed(1)} ms` + (state.stats ? `, CPU ${(100 * state.stats.cpu_share).toFixed(1)} % of a core` : "");
      }
    }
  }
  curves.draw();
  auCurves.draw();
  requestAnimationFrame(frame);
}

async function start() {
  $("start").disabled = true;
  const wantCamera = params.get("camera") === "1" || $("camera").checked;
  state.histCamera = wantCamera;
  setStatus("opening the microphone");
  try {
    mic = await openMicrophone(onChunk, {
      rate: params.get("rate") ? Number(params.get("rate")) : null, chunkMs: Number(params.get("chunk") || 10),
    });
  } catch (e) {
    setStatus(`no microphone: ${e.message || e}`);
    state.errors.push({ code: "microphone", message: String(e) });
    return;
  }
  if (wantCamera) {
    try {
      cam = await openCamera(onCameraFrame, { fps: Number(params.get("fps") || 25) });
      // a camera that stops (unplugged, permission withdrawn): the lips stop waiting for it
      cam.track.addEventListener("ended", () => {
        if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "end_video" }));
      });
    } catch (e) {
      state.notes.push(`no camera (${e.message || e}): speech alone`);
      cam = null;
    }
  }
  setStatus("connecting");
  ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => ws.send(helloMessage(mic.rate, {
    mode: cam ? "speech+au" : "speech", video_fps: cam ? cam.fps : 25, assets: true, client: "avlips page",
  }));
  ws.onmessage = (e) => (typeof e.data === "string" ? onText(JSON.parse(e.data)) : onBinary(e.data));
  ws.onclose = (e) => { if (!state.status.startsWith("error")) setStatus(`closed (${e.code}${e.reason ? ": " + e.reason : ""})`); };
  requestAnimationFrame(frame);
}

$("start").addEventListener("click", start);
if (params.get("autostart") === "1") start();
