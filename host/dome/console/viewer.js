// The viewer: a session's fit relit in WebGL 2 from its maps, by the model `dome relight` uses (fit/relight.py,
// Eq. 3 with the ambient floor; far light, no cast shadows), or one of the maps shown as it is. A large fit opens
// at a small level of its pyramid (fit/pyramid.py); zoomed in, the part on screen is read from a finer one.
"use strict";

const VERTEX = `#version 300 es
in vec2 p;
void main() { gl_Position = vec4(p, 0.0, 1.0); }`;

const FRAGMENT = `#version 300 es
precision highp float;
precision highp sampler2D;
uniform sampler2D oNormal, oAlbedo, oAxis, oSpec, oLobe, oAmbient;   // the overview level
uniform sampler2D dNormal, dAlbedo, dAxis, dSpec, dLobe, dAmbient;   // a finer level's window (the part on screen)
uniform highp usampler2D v0, v1, v2, v3;   // the fit's visibility (level 0's window): 2 bits a lamp, 16 bytes a pixel
uniform bool uShadows;
uniform ivec4 uVisLamps;
uniform vec4 uVisWeights;
uniform ivec2 uVisOrigin, uVisSize;
uniform int uOverviewScale;
uniform bool uHasAmbient, uHasDetail;
uniform vec3 uLight;
uniform int uMode, uDetailScale;
uniform float uExposure, uZoom;
uniform vec2 uOffset;
uniform ivec2 uSize, uDetailOrigin, uDetailSize;
out vec4 colour;
const vec3 LUMA = vec3(0.2126, 0.7152, 0.0722);
const float SPECULAR_COLOUR_MIN = 0.1;      // (kernels/relighting.py)

vec3 srgb(vec3 v) {
  v = clamp(v, 0.0, 1.0);
  return mix(1.055 * pow(v, vec3(1.0 / 2.4)) - 0.055, v * 12.92, vec3(lessThanEqual(v, vec3(0.0031308))));
}

// The light's visibility at a pixel of the fit (level 0): its nearest fitted lamps' levels, weighted
// (relight.visibility_weights; kernels/relighting.light_visibility); 1 outside the window read, or without shadows.
float visibility(ivec2 pf) {
  ivec2 at = pf - uVisOrigin;
  if (!uShadows || any(lessThan(at, ivec2(0))) || any(greaterThanEqual(at, uVisSize))) return 1.0;
  float s = 0.0;
  for (int i = 0; i < 4; i++) {
    int k = uVisLamps[i], b = k / 4, t = b / 4, c = b % 4;
    uvec4 v = t == 0 ? texelFetch(v0, at, 0) : t == 1 ? texelFetch(v1, at, 0) : t == 2 ? texelFetch(v2, at, 0)
                     : texelFetch(v3, at, 0);
    uint lev = (v[c] >> uint(2 * (k % 4))) & 3u;
    s += uVisWeights[i] * float(lev);
  }
  return s / 3.0;
}

vec4 shade(sampler2D N, sampler2D A, sampler2D X, sampler2D S, sampler2D B, sampler2D M, ivec2 at, ivec2 pf) {
  vec3 n = texelFetch(N, at, 0).xyz;
  vec3 a = texelFetch(A, at, 0).rgb;
  if (any(isnan(n)) || any(isnan(a))) return vec4(0.0, 0.0, 0.0, 1.0);
  vec4 lobe = texelFetch(B, at, 0);
  vec3 ax = texelFetch(X, at, 0).xyz;
  if (uMode == 1) return vec4((n + 1.0) * 0.5, 1.0);
  if (uMode == 2) return vec4(srgb(a * uExposure), 1.0);
  if (uMode == 3) { float g = isnan(lobe.x) ? 0.0 : log(max(lobe.x, 1.0)) / log(100.0); return vec4(vec3(g), 1.0); }
  if (uMode == 4) { float w = degrees(acos(clamp(ax.z, -1.0, 1.0))) / 45.0; return vec4(vec3(clamp(w, 0.0, 1.0)), 1.0); }
  vec3 s = texelFetch(S, at, 0).rgb;
  float am = dot(LUMA, a), sm = dot(LUMA, s);
  if (!(sm > SPECULAR_COLOUR_MIN * am)) s = a; else s *= (sm > 1e-9 ? am / sm : 0.0);
  vec3 floorLight = uHasAmbient ? texelFetch(M, at, 0).rgb : vec3(0.0);
  if (any(isnan(floorLight))) floorLight = vec3(0.0);
  float ln = dot(uLight, n);
  vec3 light;
  if (ln <= 0.0) { light = floorLight; }
  else {
    float pa = lobe.x, ps = lobe.y, f1 = 0.0;
    if (ps > 0.0 && !isnan(pa) && !isnan(ps)) {
      float w = degrees(acos(clamp(dot(uLight, ax), -1.0, 1.0)));
      float t = w / ps;
      f1 = pa / (1.0 + t * t) + lobe.z * w + lobe.w - 1.0;
    }
    light = max(ln * visibility(pf) * max(a + f1 * s, 0.0), floorLight);
  }
  return vec4(srgb(light * uExposure), 1.0);
}

void main() {
  vec2 po = (vec2(gl_FragCoord.x, float(uSize.y) - gl_FragCoord.y) - uOffset) / uZoom;   // overview pixels
  if (uHasDetail) {
    ivec2 at = ivec2(floor(po * float(uDetailScale))) - uDetailOrigin;
    if (all(greaterThanEqual(at, ivec2(0))) && all(lessThan(at, uDetailSize))) {
      colour = shade(dNormal, dAlbedo, dAxis, dSpec, dLobe, dAmbient, at, ivec2(floor(po * float(uOverviewScale))));
      return;
    }
  }
  ivec2 at = ivec2(floor(po));
  if (at.x < 0 || at.y < 0 || at.x >= uSize.x || at.y >= uSize.y) { colour = vec4(0.1, 0.1, 0.1, 1.0); return; }
  colour = shade(oNormal, oAlbedo, oAxis, oSpec, oLobe, oAmbient, at, ivec2(floor(po * float(uOverviewScale))));
}`;

const MAPS = ["normal", "albedo", "axis", "specular_colour", "lobe", "ambient"];
const UNIFORMS = { normal: "Normal", albedo: "Albedo", axis: "Axis", specular_colour: "Spec", lobe: "Lobe",
                   ambient: "Ambient" };

const viewer = {
  gl: null, prog: null, size: [0, 0], light: [0.5, 0.5, Math.SQRT1_2], az: 45, el: 45,
  zoom: 1, offset: [0, 0], session: null, ready: false, meta: null, detail: null, pendingDetail: null,
  shadows: false, visWindow: null,

  // Open a session's fit at its overview level (the finest no wider than maxWidth, 1024 px by default).
  async open(session, maxWidth = 1024) {
    const canvas = document.getElementById("viewer");
    const meta = await (await fetchOk(`/fit/${encodeURIComponent(session)}/meta.json?max=${maxWidth}`)).json();
    const gl = this.gl || canvas.getContext("webgl2", { preserveDrawingBuffer: true, antialias: false });
    if (!gl) throw new Error("this browser has no WebGL 2");
    this.gl = gl;
    this.meta = meta;
    const [w, h] = meta.levels[meta.overview];
    canvas.width = w;
    canvas.height = h;
    this.size = [w, h];
    this.zoom = 1; this.offset = [0, 0]; this.detail = null;
    if (!this.prog) this.prog = program(gl);
    gl.useProgram(this.prog);
    this.session = session;
    const maps = await this.fetchLevel(meta.overview, null);
    this.upload("o", 0, maps, w, h);
    gl.uniform1i(gl.getUniformLocation(this.prog, "uHasAmbient"), meta.maps.includes("ambient") ? 1 : 0);
    gl.uniform1i(gl.getUniformLocation(this.prog, "uHasDetail"), 0);
    gl.uniform1i(gl.getUniformLocation(this.prog, "uOverviewScale"), 2 ** meta.overview);
    for (let t = 0; t < 4; t++) gl.uniform1i(gl.getUniformLocation(this.prog, `v${t}`), 12 + t);
    this.visWindow = null;
    this.uploadVisibility(0, 0, 1, 1, new Uint8Array(16));       // (none yet: every unit bound)
    if (meta.visibility && meta.overview === 0) await this.loadVisibility([0, 0, w, h]);
    this.ready = true;
    this.draw();
  },

  // The fit's visibility for a window of its own pixels (cast shadows: shown where it is loaded, level 0).
  async loadVisibility(win) {
    const r = await fetchOk(`/fit/${encodeURIComponent(this.session)}/visibility.u8?x=${win[0]}&y=${win[1]}&w=${win[2]}&h=${win[3]}`);
    const w = Number(r.headers.get("X-Width")), h = Number(r.headers.get("X-Height"));
    this.uploadVisibility(win[0], win[1], w, h, new Uint8Array(await r.arrayBuffer()));
  },

  uploadVisibility(x0, y0, w, h, bytes) {
    const gl = this.gl;
    for (let t = 0; t < 4; t++) {
      const part = new Uint8Array(w * h * 4);
      for (let i = 0; i < w * h; i++) part.set(bytes.subarray(i * 16 + 4 * t, i * 16 + 4 * t + 4), i * 4);
      gl.activeTexture(gl.TEXTURE0 + 12 + t);
      gl.bindTexture(gl.TEXTURE_2D, gl.createTexture());
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8UI, w, h, 0, gl.RGBA_INTEGER, gl.UNSIGNED_BYTE, part);
    }
    gl.uniform2iv(gl.getUniformLocation(this.prog, "uVisOrigin"), [x0, y0]);
    gl.uniform2iv(gl.getUniformLocation(this.prog, "uVisSize"), [w, h]);
    this.visWindow = [x0, y0, w, h];
  },

  setShadows(on) { this.shadows = on; this.draw(); },

  async fetchLevel(level, win) {
    const q = win ? `&x=${win[0]}&y=${win[1]}&w=${win[2]}&h=${win[3]}` : "";
    const out = {};
    await Promise.all(MAPS.filter((m) => this.meta.maps.includes(m)).map(async (m) => {
      const r = await fetchOk(`/fit/${encodeURIComponent(this.session)}/${m}.f16?level=${level}${q}`);
      out[m] = { data: new Uint16Array(await r.arrayBuffer()), w: Number(r.headers.get("X-Width")),
                 h: Number(r.headers.get("X-Height")) };
    }));
    return out;
  },

  // Six textures from `first` on, named prefix + Normal, Albedo, ...; a missing map is zeros.
  upload(prefix, first, maps, w, h) {
    const gl = this.gl;
    MAPS.forEach((m, i) => {
      const channels = m === "lobe" ? 4 : 3;
      const data = maps[m] ? maps[m].data : new Uint16Array(w * h * channels);
      gl.activeTexture(gl.TEXTURE0 + first + i);
      gl.bindTexture(gl.TEXTURE_2D, gl.createTexture());
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
      gl.texImage2D(gl.TEXTURE_2D, 0, channels === 4 ? gl.RGBA16F : gl.RGB16F, w, h, 0,
                    channels === 4 ? gl.RGBA : gl.RGB, gl.HALF_FLOAT, data);
      gl.uniform1i(gl.getUniformLocation(this.prog, prefix + UNIFORMS[m]), first + i);
    });
  },

  // Zoomed in past the overview's own pixels: the finer level's pixels for the part on screen (deep zoom).
  async refineDetail() {
    const meta = this.meta;
    const step = Math.floor(Math.log2(this.zoom));
    const level = Math.max(0, meta.overview - step);
    if (level === meta.overview) {
      this.detail = null;
      this.gl.uniform1i(this.gl.getUniformLocation(this.prog, "uHasDetail"), 0);
      this.draw();
      return;
    }
    const scale = 2 ** (meta.overview - level), [w, h] = this.size, pad = 8;
    const x0 = Math.max(0, Math.floor((-this.offset[0] / this.zoom) * scale) - pad);
    const y0 = Math.max(0, Math.floor((-this.offset[1] / this.zoom) * scale) - pad);
    const x1 = Math.ceil(((w - this.offset[0]) / this.zoom) * scale) + pad;
    const y1 = Math.ceil(((h - this.offset[1]) / this.zoom) * scale) + pad;
    const ticket = Symbol("detail");
    this.pendingDetail = ticket;
    const maps = await this.fetchLevel(level, [x0, y0, x1 - x0, y1 - y0]);
    if (this.pendingDetail !== ticket) return;          // (a newer request superseded it)
    const dw = maps.normal.w, dh = maps.normal.h;
    const gl = this.gl;
    this.upload("d", 6, maps, dw, dh);
    gl.uniform1i(gl.getUniformLocation(this.prog, "uHasDetail"), 1);
    gl.uniform1i(gl.getUniformLocation(this.prog, "uDetailScale"), scale);
    gl.uniform2iv(gl.getUniformLocation(this.prog, "uDetailOrigin"), [x0, y0]);
    gl.uniform2iv(gl.getUniformLocation(this.prog, "uDetailSize"), [dw, dh]);
    this.detail = { level, x0, y0, w: dw, h: dh };
    if (level === 0 && meta.visibility) await this.loadVisibility([x0, y0, dw, dh]);
    this.draw();
  },

  async setView(zoom, offset) {
    this.zoom = Math.min(64, Math.max(1, zoom));
    this.offset = offset;
    this.draw();
    await this.refineDetail();
  },

  setLight(azDeg, elDeg) {
    const az = azDeg * Math.PI / 180, el = elDeg * Math.PI / 180;
    this.az = azDeg; this.el = elDeg;
    this.light = [Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el)];
    document.getElementById("viewer-light").textContent =
      `light: azimuth ${azDeg.toFixed(1)}°, elevation ${elDeg.toFixed(1)}°`;
    this.draw();
  },

  draw() {
    if (!this.ready) return;
    const gl = this.gl, p = this.prog;
    gl.viewport(0, 0, gl.canvas.width, gl.canvas.height);
    gl.uniform3fv(gl.getUniformLocation(p, "uLight"), this.light);
    gl.uniform1i(gl.getUniformLocation(p, "uMode"), Number(document.getElementById("viewer-mode").value));
    gl.uniform1f(gl.getUniformLocation(p, "uExposure"), Number(document.getElementById("viewer-exposure").value) || 1);
    gl.uniform1f(gl.getUniformLocation(p, "uZoom"), this.zoom);
    gl.uniform2fv(gl.getUniformLocation(p, "uOffset"), this.offset);
    gl.uniform2iv(gl.getUniformLocation(p, "uSize"), this.size);
    const [lamps, weights] = nearestLamps(this.meta.lamp_directions || [], this.light);
    gl.uniform1i(gl.getUniformLocation(p, "uShadows"), this.shadows && lamps.length === 4 ? 1 : 0);
    gl.uniform4iv(gl.getUniformLocation(p, "uVisLamps"), lamps.length === 4 ? lamps : [0, 0, 0, 0]);
    gl.uniform4fv(gl.getUniformLocation(p, "uVisWeights"), weights.length === 4 ? weights : [0, 0, 0, 0]);
    gl.drawArrays(gl.TRIANGLES, 0, 6);
  },

  // The canvas as shown: (width, height, RGBA bytes from the top row), for the tests and a saved picture.
  pixels() {
    const gl = this.gl, [w, h] = [gl.canvas.width, gl.canvas.height];
    const buf = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, buf);
    const top = new Uint8Array(w * h * 4);
    for (let r = 0; r < h; r++) top.set(buf.subarray((h - 1 - r) * w * 4, (h - r) * w * 4), r * w * 4);
    return [w, h, Array.from(top)];
  },
};

// A light's four nearest fitted lamps and their weights (relight.visibility_weights: the elevation counted twice,
// weights 1/d^2 - 1/d5^2, so a shadow moves continuously as the light does).
function nearestLamps(dirs, light, n = 4, elevationWeight = 2) {
  if (dirs.length < n) return [[], []];
  const deg = (x) => x * 180 / Math.PI;
  const el = deg(Math.asin(Math.max(-1, Math.min(1, light[2]))));
  const d = dirs.map((l, k) => {
    const ang = deg(Math.acos(Math.max(-1, Math.min(1, l[0] * light[0] + l[1] * light[1] + l[2] * light[2]))));
    const de = el - deg(Math.asin(Math.max(-1, Math.min(1, l[2]))));
    return [Math.sqrt(ang * ang + (elevationWeight * elevationWeight - 1) * de * de), k];
  }).sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  const a = d.slice(0, n + 1).map(([x]) => Math.max(x, 0.5));
  let w = a.slice(0, n).map((x) => 1 / (x * x) - (d.length > n ? 1 / (a[n] * a[n]) : 0));
  const total = w.reduce((s, x) => s + x, 0);
  w = total > 0 ? w.map((x) => x / total) : w.map(() => 1 / n);
  return [d.slice(0, n).map(([, k]) => k), w];
}

function program(gl) {
  const compile = (type, src) => {
    const sh = gl.createShader(type);
    gl.shaderSource(sh, src);
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(sh));
    return sh;
  };
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl.VERTEX_SHADER, VERTEX));
  gl.attachShader(p, compile(gl.FRAGMENT_SHADER, FRAGMENT));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
  gl.useProgram(p);
  const buf = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, buf);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 1, -1, -1, 1, -1, 1, 1, -1, 1, 1]), gl.STATIC_DRAW);
  const loc = gl.getAttribLocation(p, "p");
  gl.enableVertexAttribArray(loc);
  gl.vertexAttribPointer(loc, 2, gl.FLOAT, false, 0, 0);
  return p;
}

let laterTimer = null;
function later(f) {               // (the finer level is asked for once the view has settled)
  clearTimeout(laterTimer);
  laterTimer = setTimeout(() => f().catch((err) => problem(`the viewer: ${err.message}`)), 150);
}

async function fetchOk(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: ${(await r.text()).trim()}`);
  return r;
}

function wireViewer() {
  const canvas = document.getElementById("viewer");
  document.getElementById("viewer-form").addEventListener("submit", (e) => {
    e.preventDefault();
    viewer.open(document.getElementById("viewer-session").value.trim())
      .catch((err) => problem(`the viewer: ${err.message}`));
  });
  for (const id of ["viewer-mode", "viewer-exposure"]) document.getElementById(id).addEventListener("input", () => viewer.draw());
  document.getElementById("viewer-shadows").addEventListener("change", (e) => viewer.setShadows(e.target.checked));
  let dragging = null;
  canvas.addEventListener("pointerdown", (e) => { dragging = { x: e.clientX, y: e.clientY, pan: e.shiftKey }; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointerup", () => { dragging = null; });
  canvas.addEventListener("pointermove", (e) => {
    if (!dragging) return;
    const box = canvas.getBoundingClientRect();
    if (dragging.pan) {
      const k = canvas.width / box.width;
      viewer.offset = [viewer.offset[0] + (e.clientX - dragging.x) * k, viewer.offset[1] + (e.clientY - dragging.y) * k];
      dragging.x = e.clientX; dragging.y = e.clientY;
      viewer.draw();
      later(() => viewer.refineDetail());
      return;
    }
    const x = 2 * (e.clientX - box.left) / box.width - 1, y = 1 - 2 * (e.clientY - box.top) / box.height;
    const r = Math.min(Math.hypot(x, y), 0.999);
    viewer.setLight(Math.atan2(y, x) * 180 / Math.PI, Math.acos(r) * 180 / Math.PI);
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    viewer.zoom = Math.min(64, Math.max(1, viewer.zoom * (e.deltaY < 0 ? 1.25 : 0.8)));
    viewer.draw();
    later(() => viewer.refineDetail());
  }, { passive: false });
}

window.viewer = viewer;
document.addEventListener("DOMContentLoaded", wireViewer);
