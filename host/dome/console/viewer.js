// The viewer: a session's fit relit in WebGL 2 from its maps, by the model `dome relight` uses (fit/relight.py,
// Eq. 3 with the ambient floor; far light, no cast shadows), or one of the maps shown as it is.
"use strict";

const VERTEX = `#version 300 es
in vec2 p;
void main() { gl_Position = vec4(p, 0.0, 1.0); }`;

const FRAGMENT = `#version 300 es
precision highp float;
precision highp sampler2D;
uniform sampler2D uNormal, uAlbedo, uAxis, uSpec, uLobe, uAmbient;
uniform bool uHasAmbient;
uniform vec3 uLight;
uniform int uMode;
uniform float uExposure, uZoom;
uniform vec2 uOffset;
uniform ivec2 uSize;
out vec4 colour;
const vec3 LUMA = vec3(0.2126, 0.7152, 0.0722);
const float SPECULAR_COLOUR_MIN = 0.1;      // (kernels/relighting.py)

vec3 srgb(vec3 v) {
  v = clamp(v, 0.0, 1.0);
  return mix(1.055 * pow(v, vec3(1.0 / 2.4)) - 0.055, v * 12.92, vec3(lessThanEqual(v, vec3(0.0031308))));
}

void main() {
  vec2 px = (vec2(gl_FragCoord.x, float(uSize.y) * uZoom - gl_FragCoord.y) - uOffset) / uZoom;
  ivec2 at = ivec2(floor(px));
  if (at.x < 0 || at.y < 0 || at.x >= uSize.x || at.y >= uSize.y) { colour = vec4(0.1, 0.1, 0.1, 1.0); return; }
  vec3 n = texelFetch(uNormal, at, 0).xyz;
  vec3 a = texelFetch(uAlbedo, at, 0).rgb;
  if (any(isnan(n)) || any(isnan(a))) { colour = vec4(0.0, 0.0, 0.0, 1.0); return; }
  vec4 lobe = texelFetch(uLobe, at, 0);
  vec3 ax = texelFetch(uAxis, at, 0).xyz;
  vec3 out_;
  if (uMode == 1) { out_ = (n + 1.0) * 0.5; colour = vec4(out_, 1.0); return; }
  if (uMode == 2) { out_ = a * uExposure; colour = vec4(srgb(out_), 1.0); return; }
  if (uMode == 3) { float g = isnan(lobe.x) ? 0.0 : log(max(lobe.x, 1.0)) / log(100.0); colour = vec4(vec3(g), 1.0); return; }
  if (uMode == 4) { float w = degrees(acos(clamp(ax.z, -1.0, 1.0))) / 45.0; colour = vec4(vec3(clamp(w, 0.0, 1.0)), 1.0); return; }
  vec3 s = texelFetch(uSpec, at, 0).rgb;
  float am = dot(LUMA, a), sm = dot(LUMA, s);
  if (!(sm > SPECULAR_COLOUR_MIN * am)) s = a; else s *= (sm > 1e-9 ? am / sm : 0.0);
  vec3 floorLight = uHasAmbient ? texelFetch(uAmbient, at, 0).rgb : vec3(0.0);
  if (any(isnan(floorLight))) floorLight = vec3(0.0);
  float ln = dot(uLight, n);
  if (ln <= 0.0) { out_ = floorLight; }
  else {
    float pa = lobe.x, ps = lobe.y, f1 = 0.0;
    if (ps > 0.0 && !isnan(pa) && !isnan(ps)) {
      float w = degrees(acos(clamp(dot(uLight, ax), -1.0, 1.0)));
      float t = w / ps;
      f1 = pa / (1.0 + t * t) + lobe.z * w + lobe.w - 1.0;
    }
    out_ = max(ln * max(a + f1 * s, 0.0), floorLight);
  }
  colour = vec4(srgb(out_ * uExposure), 1.0);
}`;

const viewer = {
  gl: null, prog: null, size: [0, 0], light: [0.5, 0.5, Math.SQRT1_2], az: 45, el: 45,
  zoom: 1, offset: [0, 0], session: null, ready: false,

  async open(session) {
    const canvas = document.getElementById("viewer");
    const meta = await (await fetchOk(`/fit/${encodeURIComponent(session)}/meta.json`)).json();
    const gl = this.gl || canvas.getContext("webgl2", { preserveDrawingBuffer: true, antialias: false });
    if (!gl) throw new Error("this browser has no WebGL 2");
    this.gl = gl;
    canvas.width = meta.width;
    canvas.height = meta.height;
    this.size = [meta.width, meta.height];
    this.zoom = 1; this.offset = [0, 0];
    if (!this.prog) this.prog = program(gl);
    gl.useProgram(this.prog);
    const units = { normal: "uNormal", albedo: "uAlbedo", axis: "uAxis", specular_colour: "uSpec", lobe: "uLobe",
                    ambient: "uAmbient" };
    let unit = 0;
    for (const [name, uniform] of Object.entries(units)) {
      const have = meta.maps.includes(name);
      const data = have ? new Float32Array(await (await fetchOk(`/fit/${encodeURIComponent(session)}/${name}.f32`)).arrayBuffer())
                        : new Float32Array(meta.width * meta.height * 3);
      const channels = name === "lobe" ? 4 : 3;
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(gl.TEXTURE_2D, gl.createTexture());
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
      gl.texImage2D(gl.TEXTURE_2D, 0, channels === 4 ? gl.RGBA32F : gl.RGB32F, meta.width, meta.height, 0,
                    channels === 4 ? gl.RGBA : gl.RGB, gl.FLOAT, data);
      gl.uniform1i(gl.getUniformLocation(this.prog, uniform), unit);
      if (name === "ambient") gl.uniform1i(gl.getUniformLocation(this.prog, "uHasAmbient"), have ? 1 : 0);
      unit++;
    }
    this.session = session;
    this.ready = true;
    this.draw();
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
      return;
    }
    const x = 2 * (e.clientX - box.left) / box.width - 1, y = 1 - 2 * (e.clientY - box.top) / box.height;
    const r = Math.min(Math.hypot(x, y), 0.999);
    viewer.setLight(Math.atan2(y, x) * 180 / Math.PI, Math.acos(r) * 180 / Math.PI);
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    viewer.zoom = Math.min(16, Math.max(1, viewer.zoom * (e.deltaY < 0 ? 1.25 : 0.8)));
    viewer.draw();
  }, { passive: false });
}

window.viewer = viewer;
document.addEventListener("DOMContentLoaded", wireViewer);
