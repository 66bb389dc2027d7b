// The page's 3-D view: the depth map as a relief mesh or a point cloud, orbited with
// three.js's OrbitControls (vendored, /assets/three-0.187.0/).
//
// The surface lies in the image plane (the longer side spans [-1, 1]) and rises toward the
// viewer by the depth's nearness within the page's range: a relative model's value as it is
// (larger = nearer), a metric depth reversed. It shows the shape, not metres: a point cloud in
// metres needs a camera (`POST /v1/depth?output=ply`).

import * as THREE from 'three';
import { OrbitControls } from '/assets/three-0.187.0/OrbitControls.js';

const MESH_COLUMNS = 320; // grid resolution along the longer side
const POINT_COLUMNS = 480;

// sRGB bytes to linear floats, for three.js's linear vertex colours.
const SRGB_TO_LINEAR = Float32Array.from({ length: 256 }, (_, i) => {
  const c = i / 255;
  return c <= 0.04045 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4;
});

/** Whether WebGL works, and whether it runs in software (SwiftShader, llvmpipe). */
function probeWebgl() {
  try {
    const gl = document.createElement('canvas').getContext('webgl2');
    if (!gl) return { works: false };
    const info = gl.getExtension('WEBGL_debug_renderer_info');
    const name = info ? String(gl.getParameter(info.UNMASKED_RENDERER_WEBGL)) : '';
    gl.getExtension('WEBGL_lose_context')?.loseContext();
    return { works: true, software: /swiftshader|llvmpipe|software/i.test(name) };
  } catch {
    return { works: false };
  }
}

export class DepthViewer {
  constructor(container) {
    const gl = probeWebgl();
    if (!gl.works) throw new Error('this browser has WebGL 2 turned off');
    this.container = container;
    // Software WebGL draws every pixel on the CPU: no multisampling, one pixel per CSS pixel.
    this.renderer = new THREE.WebGLRenderer({ antialias: !gl.software, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(gl.software ? 1 : Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setClearColor(0x0f172a);
    container.append(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(38, 1, 0.01, 100);
    // Frames are drawn on demand (a change of view or data), not in a loop: an idle view
    // costs nothing, which matters for software WebGL.
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.addEventListener('change', () => this.render());
    this.object = null;
    this.key = '';
    this.visible = false;
    this.resetView();
    new ResizeObserver(() => this.resize()).observe(container);
  }

  resetView() {
    this.camera.position.set(0.45, -0.6, 3.1);
    this.camera.up.set(0, 1, 0);
    this.controls.target.set(0, 0, 0.2);
    this.controls.update();
    this.render();
  }

  resize() {
    const w = this.container.clientWidth;
    const h = this.container.clientHeight;
    if (!w || !h) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  pause() {
    this.visible = false;
  }

  /** One frame, at the next animation frame (several requests make one frame). */
  render() {
    if (!this.visible || this.frame) return;
    this.frame = requestAnimationFrame(() => {
      this.frame = 0;
      this.renderer.render(this.scene, this.camera);
      const box = this.container.parentElement;
      box.dataset.frames = String(Number(box.dataset.frames || 0) + 1);
      box.dataset.vertices = String(this.count);
      box.dataset.ready = '1';
    });
  }

  /** Builds the geometry when the data or its options changed, then runs the render loop. */
  show(o) {
    const key = [o.width, o.height, o.mode, o.relief, o.range[0], o.range[1], o.depth.length].join();
    if (key !== this.key || o.depth !== this.depth) {
      this.build(o);
      this.key = key;
      this.depth = o.depth;
    } else {
      this.setColors(o);
    }
    this.visible = true;
    this.resize();
    this.render();
  }

  build(o) {
    if (this.object) {
      this.scene.remove(this.object);
      this.object.geometry.dispose();
      this.object.material.dispose();
    }
    const columns = o.mode === 'points' ? POINT_COLUMNS : MESH_COLUMNS;
    const scale = Math.max(1, Math.max(o.width, o.height) / columns);
    const gw = Math.max(2, Math.round(o.width / scale));
    const gh = Math.max(2, Math.round(o.height / scale));
    const half = Math.max(o.width, o.height) / 2;
    const [lo, hi] = o.range;
    const span = hi - lo;
    const positions = new Float32Array(gw * gh * 3);
    const valid = new Uint8Array(gw * gh);
    // Each grid point takes the pixel at the centre of its cell (as drawImage samples the photo).
    this.cells = new Int32Array(gw * gh);
    for (let j = 0; j < gh; j++) {
      const v = Math.min(o.height - 1, Math.floor(((j + 0.5) * o.height) / gh));
      for (let i = 0; i < gw; i++) {
        const u = Math.min(o.width - 1, Math.floor(((i + 0.5) * o.width) / gw));
        const k = j * gw + i;
        const d = o.depth[v * o.width + u];
        this.cells[k] = v * o.width + u;
        let t = span > 0 ? (d - lo) / span : 0;
        if (!Number.isFinite(d)) t = 0;
        else valid[k] = 1;
        t = Math.min(1, Math.max(0, t));
        const near = o.kind === 'metric' ? 1 - t : t;
        positions[3 * k] = (u + 0.5 - o.width / 2) / half;
        positions[3 * k + 1] = -(v + 0.5 - o.height / 2) / half;
        positions[3 * k + 2] = near * o.relief;
      }
    }
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(positions, 3));
    geometry.setAttribute('color', new THREE.BufferAttribute(new Float32Array(gw * gh * 3), 3));
    this.grid = { gw, gh };
    let material;
    if (o.mode === 'points') {
      material = new THREE.PointsMaterial({ size: (2.2 * scale) / half, vertexColors: true, sizeAttenuation: true });
      this.object = new THREE.Points(geometry, material);
      this.count = gw * gh;
    } else {
      const index = [];
      for (let j = 0; j + 1 < gh; j++) {
        for (let i = 0; i + 1 < gw; i++) {
          const a = j * gw + i;
          const b = a + 1;
          const c = a + gw;
          const d = c + 1;
          if (valid[a] && valid[b] && valid[c] && valid[d]) index.push(a, c, b, b, c, d);
        }
      }
      geometry.setIndex(index);
      material = new THREE.MeshBasicMaterial({ vertexColors: true, side: THREE.DoubleSide });
      this.object = new THREE.Mesh(geometry, material);
      this.count = gw * gh;
    }
    this.scene.add(this.object);
    this.setColors(o);
  }

  /** Vertex colours: the photo (resampled to the grid) or the colour map in the page's range. */
  setColors(o) {
    if (!this.object) return;
    const { gw, gh } = this.grid;
    const colors = this.object.geometry.getAttribute('color');
    const out = colors.array;
    if (o.colors === 'photo' && o.photo.complete && o.photo.naturalWidth) {
      const c = document.createElement('canvas');
      c.width = gw;
      c.height = gh;
      const ctx = c.getContext('2d', { willReadFrequently: true });
      ctx.imageSmoothingQuality = 'high';
      ctx.drawImage(o.photo, 0, 0, gw, gh);
      const px = ctx.getImageData(0, 0, gw, gh).data;
      for (let k = 0; k < gw * gh; k++) {
        out[3 * k] = SRGB_TO_LINEAR[px[4 * k]];
        out[3 * k + 1] = SRGB_TO_LINEAR[px[4 * k + 1]];
        out[3 * k + 2] = SRGB_TO_LINEAR[px[4 * k + 2]];
      }
    } else {
      const [lo, hi] = o.range;
      const span = Math.fround(hi - lo);
      for (let k = 0; k < gw * gh; k++) {
        const d = o.depth[this.cells[k]];
        const t = span > 0 ? Math.fround(Math.fround(d - lo) / span) : 0;
        const x = Math.fround(t * 256);
        const row = 3 * (x <= 0 || !Number.isFinite(x) ? 0 : x >= 255 ? 255 : Math.floor(x));
        out[3 * k] = SRGB_TO_LINEAR[o.lut[row]];
        out[3 * k + 1] = SRGB_TO_LINEAR[o.lut[row + 1]];
        out[3 * k + 2] = SRGB_TO_LINEAR[o.lut[row + 2]];
      }
    }
    colors.needsUpdate = true;
    this.render();
  }
}
