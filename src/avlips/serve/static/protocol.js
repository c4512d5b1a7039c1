// The WebSocket protocol of `avlips serve`, version 1 (the reference is avlips/serve/protocol.py's docstring).
export const PROTOCOL_VERSION = 1;
export const KIND_AUDIO = 1, KIND_VIDEO = 2, KIND_LANDMARKS = 3, KIND_BASIS = 0x81, KIND_AVATAR = 0x82;
const HEADER_BYTES = 16;

function header(kind, format, count, seq, value, payloadBytes) {
  const buf = new ArrayBuffer(HEADER_BYTES + payloadBytes);
  const view = new DataView(buf);
  view.setUint8(0, kind);
  view.setUint8(1, format);
  view.setUint16(2, count, true);
  view.setUint32(4, seq >>> 0, true);
  view.setFloat64(8, value, true);
  return buf;
}

/** An `audio` message: float32 mono samples, stamped with the capture time of the last one (ms, page clock). */
export function audioMessage(samples, seq, captureMs) {
  const buf = header(KIND_AUDIO, 1, 0, seq, captureMs, samples.length * 4);
  new Float32Array(buf, HEADER_BYTES).set(samples);
  return buf;
}

/** A `video` message: a JPEG taken at `t` seconds on the audio clock. */
export function videoMessage(jpegBytes, seq, t) {
  const buf = header(KIND_VIDEO, 1, 0, seq, t, jpegBytes.byteLength);
  new Uint8Array(buf, HEADER_BYTES).set(new Uint8Array(jpegBytes));
  return buf;
}

export function helloMessage(sampleRate, fields = {}) {
  return JSON.stringify({ type: "hello", version: PROTOCOL_VERSION, sample_rate: sampleRate, ...fields });
}

/** [kind, header object, payload ArrayBuffer slice] of a server binary message. */
export function decodeAsset(buf) {
  const view = new DataView(buf);
  const kind = view.getUint8(0);
  const headLen = view.getUint32(4, true);
  const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, headLen)));
  return [kind, head, buf.slice(8 + headLen)];
}

/** The eigenlips basis: {crop: [h, w, 3], mean: Float32Array, components: Float32Array (K * h*w*3)}. */
export function decodeBasis(head, payload) {
  const size = head.crop[0] * head.crop[1] * head.crop[2];
  const all = new Float32Array(payload);
  return { crop: head.crop, k: head.n_components, mean: all.subarray(0, size), components: all.subarray(size) };
}
