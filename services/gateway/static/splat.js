// A WebGL2 viewer of 3D Gaussian splats (.splat files). The worker (splat-worker.js) builds the data texture and
// sorts; this thread only draws: one instanced quad per splat, its 2D covariance from the 3D one through the
// projection's Jacobian (EWA splatting), blended back to front. It draws only when the view changed, and as many
// splats (the most visible first, as the file keeps them) as the GPU draws at an interactive rate: all of a CPU
// trainer's 8,000 anywhere, a 1M-splat file in full on a real GPU, fewer under a software renderer.
// Camera convention as in the project's camera.json (OpenCV): x right, y down, z forward; the object's vertical
// axis is its y axis (the trainer's turntable spins about it).
"use strict";

const SPLAT_VS = `#version 300 es
precision highp float;
precision highp int;
uniform highp usampler2D u_data;
uniform mat4 u_view;     // camera-from-world
uniform vec2 u_focal;    // fx, fy in pixels
uniform vec2 u_size;     // viewport in pixels
in vec2 a_corner;        // quad corner, in standard deviations
in uint a_index;         // which splat (per instance, in depth order)
out vec4 v_color;
out vec2 v_uv;

void main() {
  ivec2 at = ivec2(int((a_index & 1023u) << 1), int(a_index >> 10));
  uvec4 t0 = texelFetch(u_data, at, 0);
  uvec4 t1 = texelFetch(u_data, at + ivec2(1, 0), 0);
  vec4 cam = u_view * vec4(uintBitsToFloat(t0.xyz), 1.0);
  vec2 half_size = 0.5 * u_size;
  vec2 center = u_focal * cam.xy / cam.z;  // pixels from the principal point, y down
  if (cam.z < 0.02 || any(greaterThan(abs(center), 1.3 * half_size))) {
    gl_Position = vec4(0.0, 0.0, 2.0, 1.0);  // behind the camera or well off screen: outside the clip volume
    return;
  }
  vec2 h0 = unpackHalf2x16(t1.x), h1 = unpackHalf2x16(t1.y), h2 = unpackHalf2x16(t1.z);
  mat3 sigma = mat3(h0.x, h0.y, h1.x,
                    h0.y, h1.y, h2.x,
                    h1.x, h2.x, h2.y);
  float iz = 1.0 / cam.z;
  mat3 J = mat3(u_focal.x * iz, 0.0, 0.0,
                0.0, u_focal.y * iz, 0.0,
                -u_focal.x * cam.x * iz * iz, -u_focal.y * cam.y * iz * iz, 0.0);
  mat3 T = J * mat3(u_view);
  mat3 c2 = T * sigma * transpose(T);
  float a = c2[0][0] + 0.3, b = c2[0][1], d = c2[1][1] + 0.3;  // + 0.3 px^2: a pixel's footprint (anti-aliasing)
  float mid = 0.5 * (a + d), r = length(vec2(0.5 * (a - d), b));
  float l1 = mid + r, l2 = max(mid - r, 0.05);
  vec2 e1 = abs(b) > 1e-8 ? normalize(vec2(b, l1 - a)) : (a >= d ? vec2(1.0, 0.0) : vec2(0.0, 1.0));
  vec2 e2 = vec2(-e1.y, e1.x);
  vec2 offset = a_corner.x * min(sqrt(l1), 2048.0) * e1 + a_corner.y * min(sqrt(l2), 2048.0) * e2;
  vec2 ndc = (center + offset) / half_size;
  gl_Position = vec4(ndc.x, -ndc.y, 0.0, 1.0);
  uint c = t0.w;
  v_color = vec4(float(c & 255u), float((c >> 8) & 255u), float((c >> 16) & 255u), float(c >> 24)) / 255.0;
  v_uv = a_corner;
}`;

const SPLAT_FS = `#version 300 es
precision highp float;
in vec4 v_color;
in vec2 v_uv;
out vec4 o;
void main() {
  float r2 = dot(v_uv, v_uv);
  if (r2 > 9.0) discard;  // beyond 3 standard deviations
  float alpha = v_color.a * exp(-0.5 * r2);
  if (alpha < 1.0 / 255.0) discard;
  o = vec4(v_color.rgb * alpha, alpha);  // premultiplied, blended with (1, 1 - src alpha)
}`;

class SplatViewer {
  constructor(canvas) {
    this.canvas = canvas;
    const gl = canvas.getContext("webgl2", { antialias: false, premultipliedAlpha: true, preserveDrawingBuffer: true });
    if (!gl) throw new Error("this browser has no WebGL2, which the 3D view needs");
    this.gl = gl;
    this.program = this._program(SPLAT_VS, SPLAT_FS);
    this.loc = {};
    for (const u of ["u_data", "u_view", "u_focal", "u_size"]) this.loc[u] = gl.getUniformLocation(this.program, u);
    this.vao = gl.createVertexArray();
    gl.bindVertexArray(this.vao);
    const quad = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, quad);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-3, -3, 3, -3, -3, 3, 3, 3]), gl.STATIC_DRAW);
    const corner = gl.getAttribLocation(this.program, "a_corner");
    gl.enableVertexAttribArray(corner);
    gl.vertexAttribPointer(corner, 2, gl.FLOAT, false, 0, 0);
    this.indexBuffer = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, this.indexBuffer);
    const index = gl.getAttribLocation(this.program, "a_index");
    gl.enableVertexAttribArray(index);
    gl.vertexAttribIPointer(index, 1, gl.UNSIGNED_INT, 0, 0);
    gl.vertexAttribDivisor(index, 1);
    gl.bindVertexArray(null);
    this.texture = gl.createTexture();

    this.count = 0;
    this.budget = 0; // splats drawn, and
    this.scale = 1; // the drawing buffer's resolution against the canvas's size: both adapted to the frame rate
    this.frameMs = 0;
    this.dirty = true;
    this.fov = (45 * Math.PI) / 180;
    this.autoplay = true;
    this.fit();
    this.worker = new Worker("/static/splat-worker.js");
    this.worker.onmessage = (e) => this._message(e.data);
    this.sorting = false;
    this.sortedView = null;
    this._interaction();
    this.last = performance.now();
    this.frames = 0;
    this._frame = this._frame.bind(this);
    requestAnimationFrame(this._frame);
  }

  _program(vs, fs) {
    const gl = this.gl;
    const p = gl.createProgram();
    for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error("splat shader: " + gl.getShaderInfoLog(s));
      gl.attachShader(p, s);
    }
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error("splat program: " + gl.getProgramInfoLog(p));
    return p;
  }

  // -- loading -------------------------------------------------------------------------------------------
  // Fetch a .splat through its (presigned) URL, reporting progress(fraction, text); resolves with the count.
  async load(url, progress, expectedBytes) {
    const response = await fetch(url);
    if (!response.ok) throw new Error(`object.splat: HTTP ${response.status} from storage`);
    const total = Number(response.headers.get("content-length")) || expectedBytes || 0;
    const reader = response.body.getReader();
    const parts = [];
    let got = 0;
    for (;;) {
      const { done, value } = await reader.read();
      if (done) break;
      parts.push(value);
      got += value.length;
      if (progress) progress(total ? got / total : 0, `downloading ${fmtBytes(got)}${total ? " of " + fmtBytes(total) : ""}`);
    }
    if (got % 32) throw new Error(`object.splat: ${got} bytes is not a whole number of 32-byte splats`);
    const buffer = new Uint8Array(got);
    let at = 0;
    for (const p of parts) { buffer.set(p, at); at += p.length; }
    if (progress) progress(1, `preparing ${got / 32} splats`);
    this.loaded = new Promise((resolve) => { this._resolveLoaded = resolve; });
    this.worker.postMessage({ type: "load", buffer: buffer.buffer }, [buffer.buffer]);
    this._progress = progress;
    return this.loaded;
  }

  _message(m) {
    const gl = this.gl;
    if (m.type === "progress") {
      if (this._progress) this._progress(1, `preparing ${m.done} of ${m.count} splats`);
    } else if (m.type === "texture") {
      gl.bindTexture(gl.TEXTURE_2D, this.texture);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32UI, m.width, m.height, 0, gl.RGBA_INTEGER, gl.UNSIGNED_INT, m.tex);
      this.count = m.count;
      this.center = m.center;
      this.radius = m.radius;
      this.budget = Math.min(m.count, 8192); // then grown or shrunk to the frame rate
      // until the first sort arrives: file order (most visible first)
      const order = new Uint32Array(this.budget);
      for (let i = 0; i < this.budget; i++) order[i] = i;
      this._upload(order);
      this.sortedView = null;
      this.sortedLimit = 0;
      this.dirty = true;
      if (this._progress) this._progress(1, `${m.count} splats`);
      this._resolveLoaded(m.count);
    } else if (m.type === "order") {
      this._upload(m.order);
      this.sorting = false;
      this.sortedView = m.view;
      this.sortedLimit = m.limit;
      this.dirty = true;
    }
  }

  _upload(order) {
    const gl = this.gl;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.indexBuffer);
    gl.bufferData(gl.ARRAY_BUFFER, order, gl.DYNAMIC_DRAW);
    this.drawCount = order.length;
  }

  // -- camera: an orbit about a target, in the object's unit frame ------------------------------------------
  fit() {
    this.dirty = true;
    this.target = [0, 0, 0];
    this.azimuth = 0;
    this.elevation = 0.35;
    this.distance = 1.15 / Math.sin(this.fov / 2); // radius 1 (90% of the splats) fills the view with a margin
  }

  rotate(dAzimuth, dElevation) {
    this.dirty = true;
    this.azimuth += dAzimuth;
    this.elevation = Math.max(-1.5, Math.min(1.5, this.elevation + dElevation));
  }

  // the camera's axes in the object frame (x right, y down, z forward) and its position
  axes() {
    const ce = Math.cos(this.elevation), se = Math.sin(this.elevation);
    const ca = Math.cos(this.azimuth), sa = Math.sin(this.azimuth);
    // the eye sits at target - distance * forward; elevation > 0 looks down onto the object (from -y)
    const z = [-sa * ce, se, ca * ce];
    const down = [0, 1, 0];
    const x = normalize(cross(down, z));
    const y = cross(z, x);
    const eye = this.target.map((t, i) => t - this.distance * z[i]);
    return { x, y, z, eye };
  }

  viewMatrix() {
    const { x, y, z, eye } = this.axes();
    const d = (v) => -(v[0] * eye[0] + v[1] * eye[1] + v[2] * eye[2]);
    // column-major camera-from-world: rows are the camera axes
    return new Float32Array([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0, d(x), d(y), d(z), 1]);
  }

  pan(dx, dy) {
    const { x, y } = this.axes();
    this.dirty = true;
    const k = (this.distance * Math.tan(this.fov / 2) * 2) / this.canvas.height;
    for (let i = 0; i < 3; i++) this.target[i] -= k * (dx * x[i] + dy * y[i]);
  }

  _interaction() {
    const c = this.canvas;
    let drag = null;
    c.addEventListener("contextmenu", (e) => e.preventDefault());
    c.addEventListener("pointerdown", (e) => {
      drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey };
      c.setPointerCapture(e.pointerId);
      this.setAutoplay(false);
    });
    c.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      drag.x = e.clientX; drag.y = e.clientY;
      if (drag.pan) this.pan(dx, dy);
      else this.rotate(dx * 0.008, dy * 0.008);
    });
    const end = () => { drag = null; };
    c.addEventListener("pointerup", end);
    c.addEventListener("pointercancel", end);
    c.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.distance = Math.max(0.05, Math.min(50, this.distance * Math.exp(e.deltaY * 0.0015)));
      this.dirty = true;
    }, { passive: false });
    c.addEventListener("dblclick", () => this.fit());
  }

  setAutoplay(on) {
    this.autoplay = on;
    if (this.onautoplay) this.onautoplay(on);
  }

  // -- drawing -------------------------------------------------------------------------------------------
  _frame(now) {
    const ms = now - this.last;
    this.last = now;
    if (this.autoplay && this.count) { this.azimuth += Math.min(0.1, ms / 1000) * 0.6; this.dirty = true; }
    if (this.drewLast) this._adapt(ms);
    this.drewLast = this.dirty && this.count > 0;
    if (this.dirty) this.draw();
    requestAnimationFrame(this._frame);
  }

  _adapt(ms) {
    // the time between two frames that both drew: the GPU's cost of the current count and resolution (it holds
    // the next frame back). Over ~70 ms: a coarser drawing buffer (down to half), then fewer splats (down to
    // 4096), then coarser still; under ~28 ms: the same steps back. Judged on the count the last sort delivered,
    // so each change is measured before the next.
    if (this.sortedLimit !== this.budget) return;
    this.frameMs = this.frameMs ? 0.7 * this.frameMs + 0.3 * ms : ms;
    let budget = this.budget, scale = this.scale;
    if (ms > 250) {  // one very slow frame (a software renderer): big steps, each slow frame blocks the page
      if (scale > 0.5) scale = 0.5;
      else budget = Math.max(4096, Math.floor(budget / 4));
    } else if (this.frameMs > 70) {
      if (scale > 0.5) scale = Math.max(0.5, scale * 0.75);
      else if (budget > 4096) budget = Math.max(4096, Math.floor(budget * 0.6));
      else if (scale > 0.25) scale = Math.max(0.25, scale * 0.75);
    } else if (this.frameMs < 28) {
      if (scale < 0.5) scale = Math.min(0.5, scale / 0.75);
      else if (budget < this.count) budget = Math.min(this.count, Math.ceil(budget * 1.5));
      else if (scale < 1) scale = Math.min(1, scale / 0.75);
    }
    if (budget !== this.budget || scale !== this.scale) {
      this.budget = budget;
      this.scale = scale;
      this.frameMs = 0;
      this.dirty = true; // draws, and so sorts, at the new count
      if (this.onbudget) this.onbudget(this.budget, this.count, this.scale);
    }
  }

  draw() {
    const gl = this.gl, c = this.canvas;
    const w = Math.max(1, Math.round((c.clientWidth || c.width) * this.scale));
    const h = Math.max(1, Math.round((c.clientHeight || c.height) * this.scale));
    if (c.width !== w || c.height !== h) this.dirty = true;
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    gl.viewport(0, 0, c.width, c.height);
    gl.clearColor(0, 0, 0, 0);
    gl.clear(gl.COLOR_BUFFER_BIT);
    this.dirty = false;
    if (!this.count) return;
    const view = this.viewMatrix();
    this._requestSort(view);
    const f = c.height / (2 * Math.tan(this.fov / 2));
    gl.useProgram(this.program);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.texture);
    gl.uniform1i(this.loc.u_data, 0);
    gl.uniformMatrix4fv(this.loc.u_view, false, view);
    gl.uniform2f(this.loc.u_focal, f, f);
    gl.uniform2f(this.loc.u_size, c.width, c.height);
    gl.disable(gl.DEPTH_TEST);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);
    gl.bindVertexArray(this.vao);
    gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, this.drawCount);
    gl.bindVertexArray(null);
    this.frames++;
  }

  _requestSort(view) {
    // the order depends only on the viewing direction (and the count); one sort at a time, for the latest view
    if (this.sorting) return;
    const s = this.sortedView;
    if (s && this.sortedLimit === this.budget && s[2] * view[2] + s[6] * view[6] + s[10] * view[10] > 0.99995) return;
    this.sorting = true;
    this.worker.postMessage({ type: "sort", view, limit: this.budget });
  }
}

function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
function normalize(v) { const n = Math.hypot(v[0], v[1], v[2]) || 1; return [v[0] / n, v[1] / n, v[2] / n]; }
function fmtBytes(n) {
  if (n < 1024) return `${n} B`;
  if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} KB`;
  if (n < 1024 ** 3) return `${(n / 1024 ** 2).toFixed(1)} MB`;
  return `${(n / 1024 ** 3).toFixed(2)} GB`;
}
