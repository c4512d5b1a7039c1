// The photo-real mouth on the avatar: eigenlips reconstruction (mean + lips @ components) on a canvas, blended
// into the still portrait with the feathered elliptical mask of avlips.render.feathered_mask.

function featheredMask(h, w, inner, outer) {
  const m = new Float32Array(h * w);
  for (let i = 0; i < h; i++) {
    const y = (i + 0.5 - h / 2) / (h / 2);
    for (let j = 0; j < w; j++) {
      const x = (j + 0.5 - w / 2) / (w / 2);
      const r = Math.sqrt(x * x + y * y);
      const u = Math.min(1, Math.max(0, (outer - r) / (outer - inner)));
      m[i * w + j] = u * u * (3 - 2 * u);
    }
  }
  return m;
}

export class Avatar {
  /** `canvas`: where to draw; `basis`: decodeBasis(...); `avatar`: {header, image (ImageBitmap)}. */
  constructor(canvas, basis, avatar) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.basis = basis;
    this.image = avatar.image;
    this.head = avatar.header;
    canvas.width = this.head.width;
    canvas.height = this.head.height;
    const [h, w] = basis.crop;
    this.h = h;
    this.w = w;
    this.mouth = document.createElement("canvas");
    this.mouth.width = w;
    this.mouth.height = h;
    this.mctx = this.mouth.getContext("2d");
    this.pixels = this.mctx.createImageData(w, h);
    this.alpha = featheredMask(h, w, this.head.mask.inner, this.head.mask.outer);
    const colour = this.head.colour || { gain: [1, 1, 1], offset: [0, 0, 0] };
    this.gain = colour.gain;
    this.offset = colour.offset;
    this.rgb = new Float32Array(h * w * 3);
    // crop pixel -> avatar pixel, from OpenCV's convention (pixel centres at integers) to the canvas's (at +0.5)
    const [[a, c, e], [b, d, f]] = this.head.crop_to_frame;
    this.transform = [a, b, c, d, e + 0.5 - 0.5 * (a + c), f + 0.5 - 0.5 * (b + d)];
    this.lastLips = null;
    this.draw(null);
  }

  /** The mouth of PCA coefficients `lips` (null: the mean mouth) as RGB floats. */
  reconstruct(lips) {
    const { mean, components, k } = this.basis;
    const n = mean.length;
    const out = this.rgb;
    out.set(mean);
    if (lips) {
      for (let c = 0; c < k; c++) {
        const v = lips[c];
        if (v === 0) continue;
        const row = components.subarray(c * n, (c + 1) * n);
        for (let i = 0; i < n; i++) out[i] += v * row[i];
      }
    }
    return out;
  }

  /** Draw the avatar with the mouth of `lips`; returns the mean absolute change of the mouth's pixels (0-255)
   * since the last draw, weighted by the mask. */
  draw(lips) {
    const rgb = this.reconstruct(lips);
    const px = this.pixels.data;
    let change = 0, weight = 0;
    for (let p = 0, q = 0; p < this.h * this.w; p++, q += 3) {
      let delta = 0;
      for (let ch = 0; ch < 3; ch++) {
        const v = Math.min(255, Math.max(0, this.gain[ch] * rgb[q + ch] + this.offset[ch]));
        delta += Math.abs(v - px[4 * p + ch]);
        px[4 * p + ch] = v;
      }
      const a = this.alpha[p];
      px[4 * p + 3] = 255 * a;
      change += a * delta / 3;
      weight += a;
    }
    this.mctx.putImageData(this.pixels, 0, 0);
    const g = this.ctx;
    g.setTransform(1, 0, 0, 1, 0, 0);
    g.drawImage(this.image, 0, 0);
    g.setTransform(...this.transform);
    g.imageSmoothingEnabled = true;
    g.drawImage(this.mouth, 0, 0);
    g.setTransform(1, 0, 0, 1, 0, 0);
    this.lastLips = lips;
    return weight > 0 ? change / weight : 0;
  }
}

/** Curves of the last `seconds` of a few series on a canvas. */
export class Curves {
  constructor(canvas, { seconds = 5, series = 3, colours = ["#d33", "#36c", "#393", "#c90", "#939", "#099", "#666"] } = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.seconds = seconds;
    this.series = series;
    this.colours = colours;
    this.points = [];  // [t, values[]]
  }
  add(t, values) {
    this.points.push([t, values]);
    const first = t - this.seconds;
    let drop = 0;
    while (drop < this.points.length && this.points[drop][0] < first) drop++;
    if (drop > 256) this.points.splice(0, drop);
  }
  draw() {
    const { ctx, canvas } = this;
    const W = canvas.width, H = canvas.height;
    ctx.clearRect(0, 0, W, H);
    if (!this.points.length) return;
    const end = this.points[this.points.length - 1][0];
    const start = end - this.seconds;
    let lo = Infinity, hi = -Infinity;
    for (const [t, v] of this.points) if (t >= start) for (let s = 0; s < Math.min(this.series, v.length); s++) {
      lo = Math.min(lo, v[s]);
      hi = Math.max(hi, v[s]);
    }
    if (!(hi > lo)) { hi = lo + 1; }
    for (let s = 0; s < this.series; s++) {
      ctx.strokeStyle = this.colours[s % this.colours.length];
      ctx.beginPath();
      let first = true;
      for (const [t, v] of this.points) {
        if (t < start || s >= v.length) continue;
        const x = ((t - start) / this.seconds) * W;
        const y = H - ((v[s] - lo) / (hi - lo)) * (H - 4) - 2;
        if (first) { ctx.moveTo(x, y); first = false; } else ctx.lineTo(x, y);
      }
      ctx.stroke();
    }
  }
}
