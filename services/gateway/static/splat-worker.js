// The splat viewer's worker: everything proportional to the splat count runs here, off the page's thread.
//  - "load": a .splat file (32 bytes a splat: position 3 x f32, scale 3 x f32, RGBA 4 x u8, rotation 4 x u8 as
//    q * 128 + 128, written by shared/hoi/splat/files.py) becomes the GPU texture: two RGBA32UI texels a splat,
//    (x, y, z, rgba) and the 3D covariance as six halves. Positions are moved into a unit frame (centre at the
//    origin, 90% of the splats within radius 1) so the camera can be fitted and the halves keep their precision.
//  - "sort": back-to-front order for a view, a 16-bit counting sort on view-space depth (linear in the count), of
//    the first `limit` splats: the page draws as many of the most visible as its GPU keeps up with.
"use strict";

const BYTES = 32;
let positions = null; // Float32Array, 3 per splat, in the unit frame
let count = 0;

const f32 = new Float32Array(1);
const u32 = new Uint32Array(f32.buffer);

function half(v) {
  // IEEE 754 binary16 bits of v (mantissa truncated; overflow clamps to the largest finite half)
  f32[0] = v;
  const x = u32[0];
  const sign = (x >>> 16) & 0x8000;
  const e = ((x >>> 23) & 0xff) - 112; // rebias 127 -> 15
  const m = x & 0x7fffff;
  if (e >= 31) return sign | 0x7bff;
  if (e <= 0) return e < -10 ? sign : sign | ((m | 0x800000) >>> (14 - e));
  return sign | (e << 10) | (m >>> 13);
}

function frame(src, n) {
  // centre: opacity-weighted mean; radius: the 90th percentile of distances from it (a few stray splats
  // far out should not shrink the object to a dot)
  let w = 0, cx = 0, cy = 0, cz = 0;
  for (let i = 0; i < n; i++) {
    const a = src.u8[BYTES * i + 27] / 255 + 1e-3;
    cx += a * src.f[8 * i]; cy += a * src.f[8 * i + 1]; cz += a * src.f[8 * i + 2]; w += a;
  }
  cx /= w; cy /= w; cz /= w;
  const step = Math.max(1, Math.floor(n / 100000));
  const d = [];
  for (let i = 0; i < n; i += step) {
    d.push(Math.hypot(src.f[8 * i] - cx, src.f[8 * i + 1] - cy, src.f[8 * i + 2] - cz));
  }
  d.sort((a, b) => a - b);
  const r = d.length ? Math.max(d[Math.floor(0.9 * (d.length - 1))], 1e-6) : 1;
  return { center: [cx, cy, cz], radius: r };
}

function load(buffer) {
  count = Math.floor(buffer.byteLength / BYTES);
  const src = { f: new Float32Array(buffer, 0, count * 8), u8: new Uint8Array(buffer) };
  const { center, radius } = frame(src, count);
  const k = 1 / radius;
  const width = 2048; // texels: 1024 splats a row
  const height = Math.max(1, Math.ceil((2 * count) / width));
  const tex = new Uint32Array(width * height * 4);
  const texF = new Float32Array(tex.buffer);
  const texU8 = new Uint8Array(tex.buffer);
  positions = new Float32Array(3 * count);
  for (let i = 0; i < count; i++) {
    const o = 8 * i;
    for (let c = 0; c < 3; c++) {
      const p = (src.f[o + c] - center[c]) * k;
      positions[3 * i + c] = p;
      texF[o + c] = p;
    }
    for (let c = 0; c < 4; c++) texU8[4 * (o + 3) + c] = src.u8[BYTES * i + 24 + c];
    // covariance R S S^T R^T of the rotation q = (w, x, y, z) and the scales, in the unit frame
    const sx = src.f[o + 3] * k, sy = src.f[o + 4] * k, sz = src.f[o + 5] * k;
    let qw = src.u8[BYTES * i + 28] - 128, qx = src.u8[BYTES * i + 29] - 128;
    let qy = src.u8[BYTES * i + 30] - 128, qz = src.u8[BYTES * i + 31] - 128;
    const ql = Math.hypot(qw, qx, qy, qz) || 1;
    qw /= ql; qx /= ql; qy /= ql; qz /= ql;
    // rotation matrix rows, each column scaled by that axis's scale: M = R diag(s)
    const m00 = (1 - 2 * (qy * qy + qz * qz)) * sx, m01 = 2 * (qx * qy - qw * qz) * sy, m02 = 2 * (qx * qz + qw * qy) * sz;
    const m10 = 2 * (qx * qy + qw * qz) * sx, m11 = (1 - 2 * (qx * qx + qz * qz)) * sy, m12 = 2 * (qy * qz - qw * qx) * sz;
    const m20 = 2 * (qx * qz - qw * qy) * sx, m21 = 2 * (qy * qz + qw * qx) * sy, m22 = (1 - 2 * (qx * qx + qy * qy)) * sz;
    const xx = m00 * m00 + m01 * m01 + m02 * m02, xy = m00 * m10 + m01 * m11 + m02 * m12;
    const xz = m00 * m20 + m01 * m21 + m02 * m22, yy = m10 * m10 + m11 * m11 + m12 * m12;
    const yz = m10 * m20 + m11 * m21 + m12 * m22, zz = m20 * m20 + m21 * m21 + m22 * m22;
    tex[o + 4] = (half(xx) | (half(xy) << 16)) >>> 0;
    tex[o + 5] = (half(xz) | (half(yy) << 16)) >>> 0;
    tex[o + 6] = (half(yz) | (half(zz) << 16)) >>> 0;
    if ((i & 0xffff) === 0) self.postMessage({ type: "progress", done: i, count });
  }
  self.postMessage({ type: "texture", tex, width, height, count, center, radius }, [tex.buffer]);
}

let depthKeys = null;
function sort(view, limit) {
  // only the first `limit` splats (the file keeps the most visible first): what the page can draw at its frame rate
  // view-space depth is z = row 2 of the camera-from-world matrix (column-major) applied to the position
  const n = Math.min(count, limit || count);
  const a = view[2], b = view[6], c = view[10];
  if (!depthKeys || depthKeys.length < n) depthKeys = new Float32Array(count);
  let lo = Infinity, hi = -Infinity;
  for (let i = 0; i < n; i++) {
    const z = a * positions[3 * i] + b * positions[3 * i + 1] + c * positions[3 * i + 2];
    depthKeys[i] = z;
    if (z < lo) lo = z;
    if (z > hi) hi = z;
  }
  const bins = 65536;
  const scale = hi > lo ? (bins - 1) / (hi - lo) : 0;
  const counts = new Uint32Array(bins);
  const key = new Uint16Array(n);
  for (let i = 0; i < n; i++) {
    key[i] = ((hi - depthKeys[i]) * scale) | 0; // farthest first: blended back to front
    counts[key[i]]++;
  }
  let start = 0;
  for (let j = 0; j < bins; j++) { const k = counts[j]; counts[j] = start; start += k; }
  const order = new Uint32Array(n);
  for (let i = 0; i < n; i++) order[counts[key[i]]++] = i;
  self.postMessage({ type: "order", order, view, limit: n }, [order.buffer]);
}

self.onmessage = (e) => {
  const m = e.data;
  if (m.type === "load") load(m.buffer);
  else if (m.type === "sort" && positions) sort(m.view, m.limit);
};
