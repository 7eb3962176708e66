// PRT Lighting's web viewer: scene.glb (exported by `prt export`) relit per vertex.
//
// Each mesh carries its transfer as custom attributes _PRT_T0.._PRT_Tk (VEC4:
// coefficients 4k..4k+3), its albedo (_PRT_ALBEDO) and, for sun-aware bakes, the
// suns' visibility and the bake's normal (_PRT_SUN, _PRT_SUN_N); the glTF scene's extras.prt hold the SH lighting
// (RGB per coefficient, Blender's world frame, +Z up), the suns and the order.
// The vertex shader computes albedo * max(T . L / pi + sum_s P_s max(N . s, 0) V_s / pi, 0),
// as Blender's relight does (core/relight.py, core/sun.py), and the fragment
// shader writes it with the sRGB transfer (Blender's Standard view).
//
// Turning the lighting by an angle a about the up axis is what turning the
// world's Mapping node by a about Z does in Blender: the world w -> f(Rz(a) w),
// i.e. each band's (m, -m) pair rotated by -m a (SH rotation about Z), the suns'
// directions by Rz(-a).  ?angle=DEG sets it; dragging changes it.
// document.body.dataset.ready = "1" once a frame is drawn.
//
// A lightmap-baked object (its node's extras.prt.lightmap) is relit per texel in
// the fragment shader instead: its transfer is in a file beside scene.glb
// (RGBA half floats, `blocks` images of size x size, rows from the top: block k
// coefficients 4k..4k+3, the last block the albedo), loaded as DataTextures
// (RGBA16F, bilinear, clamped to the edge, as Blender's Image Texture with Linear
// and Extend) on the mesh's TEXCOORD_0; the colour is albedo * max(T . L / pi, 0).
import * as THREE from 'three';
import { GLTFLoader } from './three/addons/loaders/GLTFLoader.js';

const MAX_ORDER = 7;        // WebGL2 guarantees 16 vertex attributes: 13 for order 7
const MAX_SUNS = 4;

// Coefficients (flat RGB, index l(l+1)+m) of the lighting turned by `degrees`
// about +Z, in the sense of a Mapping node's Z rotation.
export function rotateLightingZ(flat, order, degrees) {
  const a = degrees * Math.PI / 180;
  const out = new Float64Array(order * order * 3);
  for (let l = 0; l < order; l++) {
    const c0 = l * (l + 1);
    for (let ch = 0; ch < 3; ch++) out[3 * c0 + ch] = flat[3 * c0 + ch];
    for (let m = 1; m <= l; m++) {
      const cs = Math.cos(m * a), sn = Math.sin(m * a);
      const ip = c0 + m, im = c0 - m;
      for (let ch = 0; ch < 3; ch++) {
        const p = flat[3 * ip + ch], q = flat[3 * im + ch];
        out[3 * ip + ch] = p * cs + q * sn;
        out[3 * im + ch] = q * cs - p * sn;
      }
    }
  }
  return out;
}

// A direction (Blender world frame) as the turned world has it: Rz(-a) d.
export function rotateDirectionZ(d, degrees) {
  const a = -degrees * Math.PI / 180, c = Math.cos(a), s = Math.sin(a);
  return [c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]];
}

function vertexShader(blocks, suns) {
  const decl = [], sum = [];
  for (let k = 0; k < blocks; k++) {
    decl.push(`attribute vec4 prtT${k};`);
    sum.push(`e += vec3(dot(prtT${k}, uLr[${k}]), dot(prtT${k}, uLg[${k}]), dot(prtT${k}, uLb[${k}]));`);
  }
  const sunCode = suns ? `
    vec3 nb = prtSunNormal.xyz;          // the bake's world normal, Blender's frame
    for (int s = 0; s < ${suns}; s++) {
      e += uSunPower[s] * max(dot(nb, uSunDir[s]), 0.0) * prtSun[s];
    }` : '';
  return `
    ${decl.join('\n    ')}
    attribute vec4 prtAlbedo;
    ${suns ? 'attribute vec4 prtSun;\n    attribute vec4 prtSunNormal;\n    uniform vec3 uSunDir[' + suns + '];\n    uniform vec3 uSunPower[' + suns + '];' : ''}
    uniform vec4 uLr[${blocks}];
    uniform vec4 uLg[${blocks}];
    uniform vec4 uLb[${blocks}];
    varying vec3 vColor;
    void main() {
      vec3 e = vec3(0.0);
      ${sum.join('\n      ')}
      ${sunCode}
      vColor = prtAlbedo.rgb * max(e / 3.141592653589793, vec3(0.0));
      gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);
    }`;
}

const SRGB = `
  vec3 srgb(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(vec3(0.0031308), c));
  }`;

const FRAGMENT = `
  varying vec3 vColor;
  ${SRGB}
  void main() { gl_FragColor = vec4(srgb(vColor), 1.0); }`;

const LIGHTMAP_VERTEX = `
  varying vec2 vUv;
  void main() {
    vUv = uv;
    gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);
  }`;

// Per texel: the transfer's blocks and the albedo sampled (bilinear) at the
// fragment's lightmap UV, dotted with the lighting.
function lightmapFragment(blocks) {
  const decl = [], sum = [];
  for (let k = 0; k < blocks; k++) {
    decl.push(`uniform sampler2D uT${k};`);
    sum.push(`t = texture2D(uT${k}, vUv); e += vec3(dot(t, uLr[${k}]), dot(t, uLg[${k}]), dot(t, uLb[${k}]));`);
  }
  return `
    ${decl.join('\n    ')}
    uniform sampler2D uAlbedo;
    uniform vec4 uLr[${blocks}];
    uniform vec4 uLg[${blocks}];
    uniform vec4 uLb[${blocks}];
    varying vec2 vUv;
    ${SRGB}
    void main() {
      vec3 e = vec3(0.0);
      vec4 t;
      ${sum.join('\n      ')}
      vec3 albedo = texture2D(uAlbedo, vUv).rgb;
      gl_FragColor = vec4(srgb(albedo * max(e / 3.141592653589793, vec3(0.0))), 1.0);
    }`;
}

// The DataTextures of one lightmap: `info` its extras (size, blocks), `buffer`
// the file's bytes (blocks x size x size x 4 half floats).
export function lightmapTextures(info, buffer) {
  const n = info.size * info.size * 4;
  const halves = new Uint16Array(buffer);
  if (halves.length !== n * info.blocks) throw new Error(`${info.file}: ${halves.length} half floats, not ${n * info.blocks}`);
  const out = [];
  for (let k = 0; k < info.blocks; k++) {
    const tex = new THREE.DataTexture(halves.subarray(k * n, (k + 1) * n), info.size, info.size,
                                      THREE.RGBAFormat, THREE.HalfFloatType);
    tex.magFilter = tex.minFilter = THREE.LinearFilter;
    tex.wrapS = tex.wrapT = THREE.ClampToEdgeWrapping;
    tex.flipY = false;
    tex.generateMipmaps = false;
    tex.colorSpace = THREE.NoColorSpace;
    tex.needsUpdate = true;
    out.push(tex);
  }
  return out;
}

// Fetch the lightmap files the scene's nodes name (extras.prt.lightmap.file,
// beside the .glb): Map mesh -> DataTextures.
async function loadLightmaps(scene, glbUrl) {
  const found = [];
  scene.traverse((o) => { if (o.isMesh && o.userData.prt && o.userData.prt.lightmap) found.push(o); });
  const out = new Map();
  await Promise.all(found.map(async (mesh) => {
    const info = mesh.userData.prt.lightmap;
    const response = await fetch(new URL(info.file, glbUrl));
    if (!response.ok) throw new Error(`${info.file}: ${response.status} ${response.statusText}`);
    out.set(mesh, lightmapTextures(info, await response.arrayBuffer()));
  }));
  return out;
}

class Viewer {
  constructor(gltf, extras, lightmaps = new Map()) {
    this.lightmaps = lightmaps;
    this.extras = extras;
    this.order = Math.min(extras.order, MAX_ORDER);
    this.angle = 0;
    this.scene = gltf.scene;
    this.materials = [];
    this.suns = (extras.suns || []).slice(0, MAX_SUNS);
    const [w, h] = extras.resolution || [window.innerWidth, window.innerHeight];
    this.aspect = w / h;
    this.renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.renderer.setClearColor(0x000000, 1);
    document.body.appendChild(this.renderer.domElement);
    this.scene.traverse((o) => { if (o.isMesh) this.prepare(o); });
    this.camera = gltf.cameras && gltf.cameras.length ? gltf.cameras[0] : this.frameCamera();
    this.resize();
    window.addEventListener('resize', () => { this.resize(); this.draw(); });
    this.listen();
  }

  lightingUniforms(blocks) {
    const uniforms = {
      uLr: { value: [] }, uLg: { value: [] }, uLb: { value: [] },
      uSunDir: { value: [] }, uSunPower: { value: [] },
    };
    for (let k = 0; k < blocks; k++) {
      uniforms.uLr.value.push(new THREE.Vector4());
      uniforms.uLg.value.push(new THREE.Vector4());
      uniforms.uLb.value.push(new THREE.Vector4());
    }
    return uniforms;
  }

  // A lightmap-baked mesh: relit per texel (lightmapFragment).
  prepareLightmap(mesh, textures) {
    const info = mesh.userData.prt.lightmap;
    const blocks = Math.min(info.blocks - 1, Math.ceil(this.order * this.order / 4));
    const uniforms = this.lightingUniforms(blocks);
    for (let k = 0; k < blocks; k++) uniforms[`uT${k}`] = { value: textures[k] };
    uniforms.uAlbedo = { value: textures[info.blocks - 1] };
    const material = new THREE.ShaderMaterial({
      uniforms, vertexShader: LIGHTMAP_VERTEX, fragmentShader: lightmapFragment(blocks),
      side: THREE.DoubleSide,
    });
    material.userData.blocks = blocks;
    material.userData.loaded = mesh.material;       // the glTF's own (the relit lightmap, unlit)
    mesh.material = material;
    this.materials.push(material);
  }

  prepare(mesh) {
    if (this.lightmaps.has(mesh)) return this.prepareLightmap(mesh, this.lightmaps.get(mesh));
    const g = mesh.geometry;
    let blocks = 0;
    while (blocks < Math.ceil(this.order * this.order / 4) && g.getAttribute(`_prt_t${blocks}`)) {
      g.setAttribute(`prtT${blocks}`, g.getAttribute(`_prt_t${blocks}`));
      blocks++;
    }
    if (!blocks || !g.getAttribute('_prt_albedo')) return;     // not a PRT mesh: left as loaded
    g.setAttribute('prtAlbedo', g.getAttribute('_prt_albedo'));
    const suns = g.getAttribute('_prt_sun') && g.getAttribute('_prt_sun_n') ? this.suns.length : 0;
    if (suns) {
      g.setAttribute('prtSun', g.getAttribute('_prt_sun'));
      g.setAttribute('prtSunNormal', g.getAttribute('_prt_sun_n'));
    }
    const uniforms = this.lightingUniforms(blocks);
    for (let s = 0; s < suns; s++) {
      uniforms.uSunDir.value.push(new THREE.Vector3());
      uniforms.uSunPower.value.push(new THREE.Vector3(...this.suns[s].power));
    }
    const material = new THREE.ShaderMaterial({
      uniforms, vertexShader: vertexShader(blocks, suns), fragmentShader: FRAGMENT,
      side: THREE.DoubleSide,
    });
    material.userData.blocks = blocks;
    mesh.material = material;
    this.materials.push(material);
  }

  frameCamera() {
    const box = new THREE.Box3().setFromObject(this.scene);
    const size = box.getSize(new THREE.Vector3()).length() || 1;
    const cam = new THREE.PerspectiveCamera(40, this.aspect, size / 100, size * 10);
    const c = box.getCenter(new THREE.Vector3());
    cam.position.set(c.x + size, c.y + size * 0.6, c.z + size);
    cam.lookAt(c);
    return cam;
  }

  resize() {
    const fit = Math.min(window.innerWidth / this.aspect, window.innerHeight);
    this.renderer.setSize(Math.round(fit * this.aspect), Math.round(fit));
    this.camera.aspect = this.aspect;
    this.camera.updateProjectionMatrix();
  }

  setAngle(degrees) {
    this.angle = degrees;
    const n = this.order * this.order;
    const L = rotateLightingZ(this.extras.lighting, this.order, degrees);
    for (const m of this.materials) {
      const u = m.uniforms;
      for (let k = 0; k < m.userData.blocks; k++) {
        const v = [0, 1, 2].map((ch) => [0, 1, 2, 3].map((j) => (4 * k + j < n ? L[3 * (4 * k + j) + ch] : 0)));
        u.uLr.value[k].set(...v[0]);
        u.uLg.value[k].set(...v[1]);
        u.uLb.value[k].set(...v[2]);
      }
      u.uSunDir.value.forEach((d, s) => d.set(...rotateDirectionZ(this.suns[s].direction, degrees)));
    }
  }

  draw() {
    this.renderer.render(this.scene, this.camera);
  }

  listen() {
    const el = this.renderer.domElement;
    let last = null;
    el.addEventListener('pointerdown', (e) => { last = e.clientX; el.setPointerCapture(e.pointerId); });
    el.addEventListener('pointerup', () => { last = null; });
    el.addEventListener('pointermove', (e) => {
      if (last === null) return;
      this.setAngle(this.angle + (e.clientX - last) * 0.5);
      last = e.clientX;
      this.draw();
      status(`lighting turned ${this.angle.toFixed(1)}° about the up axis (drag to turn)`);
    });
  }

  // The baseline materials swapped in (plain): three's unlit MeshBasicMaterial,
  // textured with the glTF's own relit lightmap on lightmap-baked meshes (what an
  // engine without PRT draws).  Returns a function putting the PRT ones back.
  usePlain() {
    const swapped = [];
    const basic = new THREE.MeshBasicMaterial({ color: 0xcccccc, side: THREE.DoubleSide });
    this.scene.traverse((o) => {
      if (!o.isMesh || !this.materials.includes(o.material)) return;
      const loaded = o.material.userData.loaded;
      const map = loaded && loaded.map;
      swapped.push([o, o.material]);
      o.material = map ? new THREE.MeshBasicMaterial({ map, side: THREE.DoubleSide }) : basic;
    });
    return () => { for (const [o, m] of swapped) o.material = m; };
  }

  // Milliseconds per frame over `frames` frames, each with a new angle (the
  // lighting rotated and uploaded, the scene drawn, a pixel read back so the GPU finished).  With
  // `plain`, the baseline materials instead (usePlain: what any viewer pays for the geometry).
  benchmark(frames = 60, plain = false) {
    const gl = this.renderer.getContext();
    const restore = plain ? this.usePlain() : () => {};
    const pixel = new Uint8Array(4);
    const wait = () => gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);   // the frame done
    this.draw();
    wait();
    const t0 = performance.now();
    for (let i = 0; i < frames; i++) {
      this.setAngle(this.angle + 1);
      this.draw();
      wait();
    }
    const ms = (performance.now() - t0) / frames;
    restore();
    return ms;
  }

  // The same as frames are shown: one frame per requestAnimationFrame, the
  // lighting turned by 1 degree each, timed with performance.now() over `frames`
  // frames after `warm` unmeasured ones; one pixel is read back after the last
  // (and before the first), so the time includes every frame's GPU work, with
  // one round trip spread over all of them.  Resolves to milliseconds per frame.
  animate(frames = 120, plain = false, warm = 10) {
    const restore = plain ? this.usePlain() : () => {};
    const gl = this.renderer.getContext();
    const pixel = new Uint8Array(4);
    const wait = () => gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);
    return new Promise((resolve) => {
      let i = -warm, t0 = 0;
      const step = () => {
        if (i === 0) {
          wait();
          t0 = performance.now();
        }
        if (i === frames) {
          wait();
          const ms = (performance.now() - t0) / frames;
          restore();
          resolve(ms);
          return;
        }
        this.setAngle(this.angle + 1);
        this.draw();
        i++;
        requestAnimationFrame(step);
      };
      requestAnimationFrame(step);
    });
  }
}

let hud = true;             // ?nohud: no text over the picture (tests, screenshots)

function status(text) {
  const el = document.getElementById('status');
  if (el) el.textContent = hud ? text : '';
}

async function main() {
  const params = new URLSearchParams(window.location.search);
  hud = !params.has('nohud');
  const file = params.get('file') || 'scene.glb';
  const gltf = await new GLTFLoader().loadAsync(file);
  const extras = (gltf.scene.userData || {}).prt || (gltf.userData || {}).prt;
  if (!extras || !extras.lighting) throw new Error('scene.glb has no PRT lighting (extras.prt): export it with PRT Lighting');
  const lightmaps = await loadLightmaps(gltf.scene, new URL(file, window.location.href));
  const viewer = new Viewer(gltf, extras, lightmaps);
  viewer.setAngle(parseFloat(params.get('angle') || '0') || 0);
  viewer.draw();
  window.prt = { viewer, rotateLightingZ, rotateDirectionZ, extras };
  status('drag to turn the lighting');
  document.body.dataset.ready = '1';
}

main().catch((err) => {
  status(`error: ${err.message}`);
  document.body.dataset.error = err.message;
  console.error(err);
});
