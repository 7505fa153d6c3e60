// dshgs 4D viewer: a WebGL2 Gaussian splat renderer for scene.js (window.DSHGS_SCENE,
// written by `dshgs export --web`). A classic script that fetches nothing, so it runs from file://.
//
// Static layer: an SPZ file (decoded below). Dynamic layer: 4D Gaussians sliced at any
// time t here, as lib/dshgs/gaussians4d/slicing.py does: mu|t = mu + v (t - mu_t), the
// conditional covariance Sigma|t (time-independent), opacity x p(t) = exp(-(t - mu_t)^2 /
// (2 std_t^2)), culled where p(t) < 0.05, colour from the 4D SH at t. Each splat is
// projected as in lib/dshgs/raster/projection.py (EWA, Jacobian clamped to 1.3x the field
// of view, + 0.3 px^2, 3.33-sigma opacity-aware box), alpha = min(0.99, o exp(-d^T C d / 2))
// cut below 1/255, depth-sorted and blended back to front into a float target; the static
// layer is drawn first and the dynamic one over it (stage 06's composite, Eq. 7).
// URL options (for links): ?cam=K&t=T&static=0&dynamic=0; window.dshgsViewer for scripts.
"use strict";
(function () {
  const S = window.DSHGS_SCENE;
  const body = document.body;
  const $ = (id) => document.getElementById(id);
  const url = new URLSearchParams(location.search);
  function fail(e) {
    body.dataset.error = String((e && e.message) || e);
    $("msg").textContent = "error: " + body.dataset.error;
  }
  window.addEventListener("error", (ev) => fail(ev.error || ev.message));
  if (!S) { fail("scene.js missing or not loaded"); return; }

  // ---- data -------------------------------------------------------------------
  // web.py's ascii7: 7 bits of data per character, MSB first
  function fromAscii7(blob) {
    const s = blob.ascii7, out = new Uint8Array(blob.bytes);
    let acc = 0, nbits = 0, o = 0;
    for (let i = 0; i < s.length && o < out.length; i++) {
      acc = ((acc << 7) | s.charCodeAt(i)) & 0x7fff;
      nbits += 7;
      if (nbits >= 8) { nbits -= 8; out[o++] = (acc >> nbits) & 255; }
    }
    return out;
  }
  async function gunzip(u8) {
    const stream = new Blob([u8]).stream().pipeThrough(new DecompressionStream("gzip"));
    return new Uint8Array(await new Response(stream).arrayBuffer());
  }
  function covFromQuatScale(cov, i, w, x, y, z, sx, sy, sz) {
    const n = Math.hypot(w, x, y, z) || 1;
    w /= n; x /= n; y /= n; z /= n;
    const R = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
               2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
               2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)];
    const s = [sx, sy, sz], M = new Array(9);
    for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++) M[r * 3 + c] = R[r * 3 + c] * s[c];
    const dot = (a, b) => M[a * 3] * M[b * 3] + M[a * 3 + 1] * M[b * 3 + 1] + M[a * 3 + 2] * M[b * 3 + 2];
    cov.set([dot(0, 0), dot(0, 1), dot(0, 2), dot(1, 1), dot(1, 2), dot(2, 2)], i * 6);
  }
  // SPZ version 2 (nianticlabs/spz): header, then positions, alphas, colours, scales, rotations, SH.
  // SPZ is RUB, the scene RDF (OpenCV): y and z negated on the way in (spz.py, FLIP_*)
  const FLIP_SH = [1, -1, -1, 1, -1, 1, 1, -1, 1, -1, 1, -1, -1, 1, -1, 1];
  function decodeSpz(raw) {
    const dv = new DataView(raw.buffer, raw.byteOffset, raw.byteLength);
    if (dv.getUint32(0, true) !== 0x5053474e) throw new Error("not an SPZ stream");
    const version = dv.getUint32(4, true), n = dv.getUint32(8, true), deg = raw[12], fb = raw[13];
    if (version !== 2 || deg > 3) throw new Error("SPZ version " + version + ", SH degree " + deg + " not supported");
    const K = (deg + 1) * (deg + 1);
    let o = 16;
    const pos = raw.subarray(o, o += n * 9), alpha = raw.subarray(o, o += n);
    const col = raw.subarray(o, o += n * 3), scl = raw.subarray(o, o += n * 3);
    const rot = raw.subarray(o, o += n * 3), shq = raw.subarray(o, o += n * (K - 1) * 3);
    if (o !== raw.length) throw new Error("SPZ size mismatch");
    const L = { n, K, means: new Float32Array(n * 3), cov: new Float32Array(n * 6),
                opacity: new Float32Array(n), sh: new Float32Array(n * K * 3) };
    const f = 1 / (1 << fb);
    for (let i = 0; i < n * 3; i++) {
      let v = pos[i * 3] | (pos[i * 3 + 1] << 8) | (pos[i * 3 + 2] << 16);
      if (v & 0x800000) v -= 0x1000000;
      L.means[i] = v * f * (i % 3 === 0 ? 1 : -1);
    }
    for (let i = 0; i < n; i++) {
      const x = rot[i * 3] / 127.5 - 1, y = 1 - rot[i * 3 + 1] / 127.5, z = 1 - rot[i * 3 + 2] / 127.5;
      const w = Math.sqrt(Math.max(0, 1 - x * x - y * y - z * z));
      const e = (k) => Math.exp(scl[i * 3 + k] / 16 - 10);
      covFromQuatScale(L.cov, i, w, x, y, z, e(0), e(1), e(2));
      L.opacity[i] = alpha[i] / 255;
      for (let c = 0; c < 3; c++) L.sh[i * K * 3 + c] = (col[i * 3 + c] / 255 - 0.5) / 0.15;
      for (let j = 0; j < (K - 1) * 3; j++)
        L.sh[i * K * 3 + 3 + j] = FLIP_SH[1 + Math.floor(j / 3)] * (shq[i * (K - 1) * 3 + j] - 128) / 128;
    }
    return L;
  }
  // the dynamic layer's planes (web.py, dynamic_fields): value = q * scale + offset, [i * dim + c]
  function decodeFields(raw, d) {
    const out = {};
    let o = 0;
    for (const fd of d.fields) {
      const size = fd.type === "u8" ? 1 : 2, v = new Float32Array(d.n * fd.dim), mod = size === 1 ? 256 : 65536;
      for (let c = 0; c < fd.dim; c++) {  // a u16 plane: its n low bytes, then its n high bytes
        let q = 0;
        const lo = o + c * d.n * size;
        for (let i = 0; i < d.n; i++) {
          const x = size === 1 ? raw[lo + i] : raw[lo + i] | (raw[lo + d.n + i] << 8);
          q = fd.delta ? (q + x) % mod : x;  // delta planes: differences from the previous value
          v[i * fd.dim + c] = q * fd.scale + fd.offset;
        }
      }
      out[fd.name] = v;
      o += d.n * fd.dim * size;
    }
    return out;
  }
  function decodeDynamic(raw, d) {
    const f = decodeFields(raw, d), n = d.n, T = d.time_degree + 1, K = (d.sh_degree + 1) * (d.sh_degree + 1);
    const D = { n, K, T, period: d.time_period, cull: d.cull, means: new Float32Array(n * 3),
                mu_t: f.mu_t, vel: new Float32Array(n * 3), cov: new Float32Array(n * 6), std_t: new Float32Array(n),
                opacity: f.opacity, sh: new Float32Array(n * K * T * 3) };
    for (let i = 0; i < n; i++) {
      for (let c = 0; c < 3; c++) { D.means[i * 3 + c] = f["pos" + c][i]; D.vel[i * 3 + c] = f["vel" + c][i]; }
      const x = f.quat_xyz[i * 3], y = f.quat_xyz[i * 3 + 1], z = f.quat_xyz[i * 3 + 2];
      const e = (k) => Math.exp(f.log_scale[i * 3 + k]);
      covFromQuatScale(D.cov, i, Math.sqrt(Math.max(0, 1 - x * x - y * y - z * z)), x, y, z, e(0), e(1), e(2));
      D.std_t[i] = Math.exp(f.log_std_t[i]);
      let r = 0;
      for (let b = 0; b < T; b++) for (let k = 0; k < K; k++) for (let c = 0; c < 3; c++) {
        const dst = ((i * T + b) * K + k) * 3 + c;
        D.sh[dst] = k === 0 ? f.sh_dc[(i * T + b) * 3 + c] : f.sh_rest[i * T * (K - 1) * 3 + r++];
      }
    }
    return D;
  }

  // the rigid movers (web.py, rigid_fields): poses [O,F,8] then rows [n, 11 + 3K + 3T]
  function decodeRigid(raw, d) {
    const a = new Float32Array(raw.buffer, raw.byteOffset, raw.byteLength / 4);
    const O = d.n_objects, F = d.n_frames, K = d.K, T = d.T, w = 11 + 3 * K + 3 * T;
    return { rigid: true, n: d.n, O, F, K, T, w, poses: a.subarray(0, O * F * 8), rows: a.subarray(O * F * 8) };
  }
  // object o's pose at time t: [R (row-major 9), t (3)] or null where it is not drawn (RigidLayer.at_time)
  function rigidPose(L, o, t) {
    const x = Math.min(Math.max(t, 0), 1) * Math.max(L.F - 1, 0), f0 = Math.floor(x), f1 = Math.min(f0 + 1, L.F - 1);
    let s = x - f0;
    const P = (f) => L.poses.subarray((o * L.F + f) * 8, (o * L.F + f + 1) * 8);
    let a = P(f0), b = P(f1);
    if (s < 1e-6 || f1 === f0) { b = a; s = 0; } else if (s > 1 - 1e-6) { a = b; s = 0; }
    if (a[7] < 0.5 || b[7] < 0.5) return null;
    let dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3], sg = 1;
    if (dot < 0) { dot = -dot; sg = -1; }
    const th = Math.acos(Math.min(dot, 1)), st = Math.sin(th);
    const wa = th < 1e-4 ? 1 - s : Math.sin((1 - s) * th) / st, wb = (th < 1e-4 ? s : Math.sin(s * th) / st) * sg;
    let [qw, qx, qy, qz] = [0, 1, 2, 3].map((k) => wa * a[k] + wb * b[k]);
    const n = Math.hypot(qw, qx, qy, qz) || 1; qw /= n; qx /= n; qy /= n; qz /= n;
    const R = [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy),
               2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx),
               2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)];
    return [R, [0, 1, 2].map((k) => (1 - s) * a[4 + k] + s * b[4 + k])];
  }

  // ---- shading (lib/dshgs/raster/sh.py) ----------------------------------------
  const C0 = 0.28209479177387814, C1 = 0.4886025119029199;
  const C2 = [1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396];
  const C3 = [-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
              -0.4570457994644658, 1.445305721320277, -0.5900435899266435];
  // colour = max(SH(dir) + 0.5, 0) of coefficients sh[base + k*3 + c], k < K
  function shade(out, o, sh, base, K, dx, dy, dz) {
    const n = Math.hypot(dx, dy, dz) || 1, x = dx / n, y = dy / n, z = dz / n;
    const b = [C0];
    if (K > 1) b.push(-C1 * y, C1 * z, -C1 * x);
    if (K > 4) {
      const xx = x * x, yy = y * y, zz = z * z;
      b.push(C2[0] * x * y, C2[1] * y * z, C2[2] * (2 * zz - xx - yy), C2[3] * x * z, C2[4] * (xx - yy));
      if (K > 9) b.push(C3[0] * y * (3 * xx - yy), C3[1] * x * y * z, C3[2] * y * (4 * zz - xx - yy),
                        C3[3] * z * (2 * zz - 3 * xx - 3 * yy), C3[4] * x * (4 * zz - xx - yy),
                        C3[5] * z * (xx - yy), C3[6] * x * (xx - 3 * yy));
    }
    for (let c = 0; c < 3; c++) {
      let v = 0.5;
      for (let k = 0; k < K; k++) v += b[k] * sh[base + k * 3 + c];
      out[o + c] = Math.max(v, 0);
    }
  }

  // ---- GL -------------------------------------------------------------------------
  const canvas = $("view");
  canvas.width = S.width; canvas.height = S.height;
  const zoom = Math.max(1, Math.floor(Math.min(window.innerWidth / S.width, (window.innerHeight - 60) / S.height)));
  canvas.style.width = S.width * zoom + "px"; canvas.style.height = S.height * zoom + "px";
  const gl = canvas.getContext("webgl2", { antialias: false, alpha: false, preserveDrawingBuffer: true, depth: false });
  if (!gl) { fail("WebGL2 is not available in this browser"); return; }
  const VS = `#version 300 es
  precision highp float;
  layout(location=0) in vec2 corner;
  layout(location=1) in vec3 center;
  layout(location=2) in vec3 covA;   // xx xy xz
  layout(location=3) in vec3 covB;   // yy yz zz
  layout(location=4) in vec4 rgba;
  uniform vec3 r0, r1, r2, tr;       // world_to_camera rows and translation
  uniform vec4 intr;                 // fx fy cx cy (COLMAP pixels)
  uniform vec2 size;
  out vec4 vColor; out vec2 vD; flat out vec3 vConic;
  void main() {
    vec3 p = vec3(dot(r0, center), dot(r1, center), dot(r2, center)) + tr;
    float fx = intr.x, fy = intr.y, cx = intr.z, cy = intr.w, op = rgba.a;
    if (p.z <= 0.01 || op < 1.0 / 255.0) { gl_Position = vec4(0, 0, 2, 1); return; }
    float tx = p.z * clamp(p.x / p.z, -(cx / fx + 0.15 * size.x / fx), (size.x - cx) / fx + 0.15 * size.x / fx);
    float ty = p.z * clamp(p.y / p.z, -(cy / fy + 0.15 * size.y / fy), (size.y - cy) / fy + 0.15 * size.y / fy);
    float iz = 1.0 / p.z;
    vec3 T0 = fx * iz * r0 - fx * tx * iz * iz * r2;
    vec3 T1 = fy * iz * r1 - fy * ty * iz * iz * r2;
    mat3 V = mat3(covA.x, covA.y, covA.z, covA.y, covB.x, covB.y, covA.z, covB.y, covB.z);
    vec3 VT0 = V * T0, VT1 = V * T1;
    float a = dot(T0, VT0) + 0.3, b = dot(T1, VT0), c = dot(T1, VT1) + 0.3;
    float det = a * c - b * b;
    if (!(det > 0.0)) { gl_Position = vec4(0, 0, 2, 1); return; }
    vConic = vec3(c, -b, a) / det;
    vec2 m = vec2(fx * p.x * iz + cx, fy * p.y * iz + cy);
    float ext = min(3.33, sqrt(2.0 * log(255.0 * op)));
    vec2 rad = ceil(ext * sqrt(vec2(a, c)));
    vD = corner * rad;
    vec2 px = m + vD;
    gl_Position = vec4(2.0 * px.x / size.x - 1.0, 1.0 - 2.0 * px.y / size.y, 0, 1);
    vColor = rgba;
  }`;
  const FS = `#version 300 es
  precision highp float;
  in vec4 vColor; in vec2 vD; flat in vec3 vConic;
  out vec4 frag;
  void main() {
    float power = -0.5 * (vConic.x * vD.x * vD.x + vConic.z * vD.y * vD.y) - vConic.y * vD.x * vD.y;
    if (power > 0.0) discard;
    float alpha = min(0.99, vColor.a * exp(power));
    if (alpha < 1.0 / 255.0) discard;
    frag = vec4(vColor.rgb * alpha, alpha);
  }`;
  const BLIT_VS = `#version 300 es
  void main() { vec2 p = vec2((gl_VertexID << 1) & 2, gl_VertexID & 2); gl_Position = vec4(p * 2.0 - 1.0, 0, 1); }`;
  const BLIT_FS = `#version 300 es
  precision highp float; uniform sampler2D img; out vec4 frag;
  void main() { frag = vec4(clamp(texelFetch(img, ivec2(gl_FragCoord.xy), 0).rgb, 0.0, 1.0), 1.0); }`;
  function program(vs, fs) {
    const p = gl.createProgram();
    for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
      const s = gl.createShader(type);
      gl.shaderSource(s, src); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      gl.attachShader(p, s);
    }
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  }
  // GL resources; made again when a lost context is restored (a GPU process restart)
  const STRIDE = 13;
  let prog, blit, U, vao, inst, fbo;
  function initGL() {
    prog = program(VS, FS); blit = program(BLIT_VS, BLIT_FS); U = {};
    for (const n of ["r0", "r1", "r2", "tr", "intr", "size"]) U[n] = gl.getUniformLocation(prog, n);
    vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, gl.createBuffer());
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 1, -1, -1, 1, 1, 1]), gl.STATIC_DRAW);
    gl.enableVertexAttribArray(0);
    gl.vertexAttribPointer(0, 2, gl.FLOAT, false, 0, 0);
    inst = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, inst);
    [[1, 3, 0], [2, 3, 3], [3, 3, 6], [4, 4, 9]].forEach(([loc, n, off]) => {
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, n, gl.FLOAT, false, STRIDE * 4, off * 4);
      gl.vertexAttribDivisor(loc, 1);
    });
    // a float target: blending many splats in 8 bits would round at every step
    fbo = null;
    if (gl.getExtension("EXT_color_buffer_float")) {
      const tex = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, tex);
      gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA16F, S.width, S.height);
      fbo = gl.createFramebuffer();
      gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
      gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
      if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE) fbo = null;
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    }
  }
  initGL();
  let restored = Promise.resolve();
  canvas.addEventListener("webglcontextlost", (e) => {
    e.preventDefault();  // ask for a restore
    body.dataset.contextLost = +(body.dataset.contextLost || 0) + 1;
    restored = new Promise((resolve) => canvas.addEventListener("webglcontextrestored", () => {
      initGL(); dirty = true; resolve();
    }, { once: true }));
  });

  // ---- state --------------------------------------------------------------------
  let stat = null, dyn = null, rig = null, cam = null, time = 0, playing = true, dirty = true;
  let staticCache = null, staticKey = "";
  function setCamera(k) {
    const c = S.cameras[k], m = c.w2c, K = c.K;
    cam = { R: [m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2]],
            t: [m[0][3], m[1][3], m[2][3]], K: [K[0][0], K[1][1], K[0][2], K[1][2]] };
    dirty = true;
  }
  function centre() {
    const R = cam.R, t = cam.t;
    return [-(R[0] * t[0] + R[3] * t[1] + R[6] * t[2]), -(R[1] * t[0] + R[4] * t[1] + R[7] * t[2]),
            -(R[2] * t[0] + R[5] * t[1] + R[8] * t[2])];
  }
  // the rigid movers' instances at time t, unsorted: {rows, depth, keep}
  function rigidRows(L, t) {
    const C = centre(), Rc = cam.R, tr = cam.t, n = L.n, K = L.K, w = L.w;
    const rows = new Float32Array(n * STRIDE), depth = new Float32Array(n), keep = [];
    const poses = Array.from({ length: L.O }, (_, o) => rigidPose(L, o, t)), sh = new Float32Array(K * 3);
    for (let i = 0; i < n; i++) {
      const g = L.rows.subarray(i * w, (i + 1) * w), P = poses[Math.round(g[0])];
      if (!P) continue;
      const [R, T] = P, m = [g[1], g[2], g[3]];
      const x = R[0] * m[0] + R[1] * m[1] + R[2] * m[2] + T[0];
      const y = R[3] * m[0] + R[4] * m[1] + R[5] * m[2] + T[1];
      const z = R[6] * m[0] + R[7] * m[1] + R[8] * m[2] + T[2];
      const c = [[g[4], g[5], g[6]], [g[5], g[7], g[8]], [g[6], g[8], g[9]]];  // R C R^T
      const RC = [0, 1, 2].map((r) => [0, 1, 2].map((k) => R[r * 3] * c[0][k] + R[r * 3 + 1] * c[1][k] + R[r * 3 + 2] * c[2][k]));
      const cw = (r, k) => RC[r][0] * R[k * 3] + RC[r][1] * R[k * 3 + 1] + RC[r][2] * R[k * 3 + 2];
      const r0 = i * STRIDE;
      rows[r0] = x; rows[r0 + 1] = y; rows[r0 + 2] = z;
      rows.set([cw(0, 0), cw(0, 1), cw(0, 2), cw(1, 1), cw(1, 2), cw(2, 2)], r0 + 3);
      for (let j = 0; j < K * 3; j++) sh[j] = g[11 + j];
      for (let k = 1; k <= L.T; k++) for (let ch = 0; ch < 3; ch++)
        sh[ch] += g[11 + 3 * K + 3 * (k - 1) + ch] * Math.cos(Math.PI * k * t);
      if (K > 1) for (let ch = 0; ch < 3; ch++) {  // band 1 is C1 g.d, g = (-c3, -c1, c2): g -> R g
        const v = [-sh[9 + ch], -sh[3 + ch], sh[6 + ch]];
        const gx = R[0] * v[0] + R[1] * v[1] + R[2] * v[2], gy = R[3] * v[0] + R[4] * v[1] + R[5] * v[2],
              gz = R[6] * v[0] + R[7] * v[1] + R[8] * v[2];
        sh[3 + ch] = -gy; sh[6 + ch] = gz; sh[9 + ch] = -gx;
      }
      shade(rows, r0 + 9, sh, 0, K, x - C[0], y - C[1], z - C[2]);
      rows[r0 + 12] = g[10];
      depth[i] = Rc[6] * x + Rc[7] * y + Rc[8] * z + tr[2];
      keep.push(i);
    }
    return { rows, depth, keep };
  }
  // instances sorted far to near: [n * STRIDE] floats, from one or more {rows, depth, keep}
  function sorted(parts) {
    const all = [];
    parts.forEach((p, k) => p.keep.forEach((i) => all.push([p.depth[i], k, i])));
    all.sort((a, b) => b[0] - a[0]);
    const out = new Float32Array(all.length * STRIDE);
    all.forEach(([, k, i], j) => out.set(parts[k].rows.subarray(i * STRIDE, (i + 1) * STRIDE), j * STRIDE));
    return out;
  }
  // one layer's instances, sorted far to near: [n * STRIDE] floats
  function layerInstances(L, t) {
    return sorted([layerRows(L, t)]);
  }
  function layerRows(L, t) {
    const C = centre(), R = cam.R, tr = cam.t, n = L.n;
    const rows = new Float32Array(n * STRIDE), depth = new Float32Array(n), keep = [];
    const K = L.K, T = L.T || 1, coeffs = new Float32Array(K * 3);
    for (let i = 0; i < n; i++) {
      let x = L.means[i * 3], y = L.means[i * 3 + 1], z = L.means[i * 3 + 2], op = L.opacity[i];
      let shBuf = L.sh, base = i * K * 3;
      if (L.vel) { // 4D: slice at t
        const dt = t - L.mu_t[i], u = dt / L.std_t[i], p = Math.exp(-0.5 * u * u);
        if (p < L.cull) continue;
        x += L.vel[i * 3] * dt; y += L.vel[i * 3 + 1] * dt; z += L.vel[i * 3 + 2] * dt;
        op *= p;
        coeffs.fill(0);
        for (let b = 0; b < T; b++) {
          const w = Math.cos(2 * Math.PI * b * dt / L.period), o = (i * T + b) * K * 3;
          for (let j = 0; j < K * 3; j++) coeffs[j] += w * L.sh[o + j];
        }
        shBuf = coeffs; base = 0;
      }
      const r = i * STRIDE;
      rows[r] = x; rows[r + 1] = y; rows[r + 2] = z;
      for (let j = 0; j < 6; j++) rows[r + 3 + j] = L.cov[i * 6 + j];
      shade(rows, r + 9, shBuf, base, K, x - C[0], y - C[1], z - C[2]);
      rows[r + 12] = op;
      depth[i] = R[6] * x + R[7] * y + R[8] * z + tr[2];
      keep.push(i);
    }
    return { rows, depth, keep };
  }
  function draw() {
    const parts = [];
    if (stat && $("static").checked) {
      const key = cam.R.join() + cam.t.join();
      if (key !== staticKey) { staticCache = layerInstances(stat, 0); staticKey = key; }
      parts.push(staticCache);
    }
    if ((dyn || rig) && $("dynamic").checked)  // 4D and rigid movers: one layer, sorted together (06)
      parts.push(sorted([...(dyn ? [layerRows(dyn, time)] : []), ...(rig ? [rigidRows(rig, time)] : [])]));
    const total = parts.reduce((s, p) => s + p.length, 0), all = new Float32Array(total);
    let o = 0;
    for (const p of parts) { all.set(p, o); o += p.length; }
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.viewport(0, 0, S.width, S.height);
    gl.clearColor(0, 0, 0, 1); gl.clear(gl.COLOR_BUFFER_BIT);
    gl.useProgram(prog);
    gl.bindVertexArray(vao);
    const R = cam.R;
    gl.uniform3f(U.r0, R[0], R[1], R[2]); gl.uniform3f(U.r1, R[3], R[4], R[5]); gl.uniform3f(U.r2, R[6], R[7], R[8]);
    gl.uniform3f(U.tr, cam.t[0], cam.t[1], cam.t[2]);
    gl.uniform4f(U.intr, cam.K[0], cam.K[1], cam.K[2], cam.K[3]);
    gl.uniform2f(U.size, S.width, S.height);
    gl.bindBuffer(gl.ARRAY_BUFFER, inst);
    gl.bufferData(gl.ARRAY_BUFFER, all, gl.DYNAMIC_DRAW);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);
    gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, total / STRIDE);
    gl.disable(gl.BLEND);
    if (fbo) {
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
      gl.useProgram(blit);
      gl.bindVertexArray(null);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
    }
    $("frame").textContent = "t = " + time.toFixed(3) + "  (frame " + (time * (nFrames() - 1)).toFixed(1) + ")";
  }

  // ---- UI -------------------------------------------------------------------------
  const sel = $("camera");
  S.cameras.forEach((c, k) => {
    const o = document.createElement("option");
    o.value = k; o.textContent = "frame " + c.frame + (c.interpolated ? " (interpolated pose)" : "");
    sel.appendChild(o);
  });
  const nFrames = () => (dyn ? S.dynamic.n_frames : S.cameras.length);
  const frameTime = (k) => S.cameras[k].frame / Math.max(nFrames() - 1, 1);
  // the picker puts the view at input frame k: its pose, intrinsics and time
  sel.onchange = () => { setCamera(+sel.value); time = frameTime(+sel.value); $("time").value = time; };
  function follow() {  // "follow": the view rides along the input cameras while the clip plays
    const f = Math.round(time * (nFrames() - 1));
    const k = S.cameras.findIndex((c) => c.frame === f);
    if (k >= 0 && +sel.value !== k) { sel.value = k; setCamera(k); }
  }
  $("play").onclick = () => { playing = !playing; $("play").textContent = playing ? "pause" : "play"; };
  $("time").oninput = () => { time = +$("time").value; playing = false; $("play").textContent = "play"; dirty = true; };
  $("static").onchange = $("dynamic").onchange = () => { dirty = true; };
  let drag = null;
  canvas.onmousedown = (e) => { drag = [e.clientX, e.clientY]; };
  window.onmouseup = () => { drag = null; };
  window.onmousemove = (e) => {
    if (!drag) return;
    const ay = (e.clientX - drag[0]) * 0.005, ax = (e.clientY - drag[1]) * 0.005;
    drag = [e.clientX, e.clientY];
    const C = centre(), cy = Math.cos(ay), sy = Math.sin(ay), cx = Math.cos(ax), sx = Math.sin(ax);
    const D = [cy, 0, -sy, sy * sx, cx, cy * sx, sy * cx, -sx, cy * cx]; // rotation in camera axes
    const R = cam.R, N = new Array(9);
    for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++)
      N[r * 3 + c] = D[r * 3] * R[c] + D[r * 3 + 1] * R[3 + c] + D[r * 3 + 2] * R[6 + c];
    cam.R = N;
    cam.t = [0, 1, 2].map((r) => -(N[r * 3] * C[0] + N[r * 3 + 1] * C[1] + N[r * 3 + 2] * C[2]));
    dirty = true;
  };
  canvas.onwheel = (e) => {
    e.preventDefault();
    cam.t[2] += e.deltaY > 0 ? 0.05 * Math.abs(cam.t[2]) + 0.01 : -(0.05 * Math.abs(cam.t[2]) + 0.01);
    dirty = true;
  };

  let last = performance.now(), since = last, frames = 0;
  function loop(now) {
    if (playing) {
      const clip = Math.max(1, nFrames() - 1) / S.fps;
      time = (time + (now - last) / 1000 / clip) % 1;
      $("time").value = time;
      if ($("follow").checked) follow();
      dirty = true;
    }
    last = now;
    if (dirty && !gl.isContextLost()) { draw(); dirty = false; frames++; }
    if (now - since > 1000) { $("fps").textContent = (1000 * frames / (now - since)).toFixed(1) + " fps"; frames = 0; since = now; }
    requestAnimationFrame(loop);
  }

  async function start() {
    stat = decodeSpz(await gunzip(fromAscii7(S.static_spz)));
    stat.T = 1;
    if (S.dynamic && S.dynamic.n) dyn = decodeDynamic(await gunzip(fromAscii7(S.dynamic.data)), S.dynamic);
    if (S.rigid && S.rigid.n) rig = decodeRigid(await gunzip(fromAscii7(S.rigid.data)), S.rigid);
    const k = Math.min(Math.max(+(url.get("cam") || 0), 0), S.cameras.length - 1);
    sel.value = k; setCamera(k);
    if (url.get("static") === "0") $("static").checked = false;
    if (url.get("dynamic") === "0") $("dynamic").checked = false;
    if (url.has("t")) { time = +url.get("t"); playing = false; $("play").textContent = "play"; $("time").value = time; }
    draw();
    body.dataset.counts = stat.n + "," + ((dyn ? dyn.n : 0) + (rig ? rig.n : 0));
    if (url.get("shot") === "1") body.dataset.shot = canvas.toDataURL("image/png");
    // for scripts and tests: show(t, camera, {static, dynamic}) draws and returns a PNG data URL
    window.dshgsViewer = {
      async show(t, k, layers) {
        playing = false; time = t; sel.value = k; setCamera(k);
        $("static").checked = !layers || layers.static !== false;
        $("dynamic").checked = !layers || layers.dynamic !== false;
        for (;;) {  // a context lost meanwhile draws nothing: wait for its restore, draw again
          await restored;
          draw(); dirty = false;
          const png = canvas.toDataURL("image/png");
          if (!gl.isContextLost()) return png;
        }
      },
      async bench(n) {
        await restored;
        const px = new Uint8Array(4), t0 = performance.now();
        for (let i = 0; i < n; i++) { time = (time + 0.01) % 1; draw(); gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px); }
        return 1000 * n / (performance.now() - t0);
      },
      counts: [stat.n, (dyn ? dyn.n : 0) + (rig ? rig.n : 0)],
    };
    body.dataset.ready = "1";
    if (!url.has("t") && !url.has("shot")) requestAnimationFrame((n) => { last = n; loop(n); });
  }
  start().catch(fail);
})();
