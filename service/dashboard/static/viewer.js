// The 3D viewer of the job page: the mesh (binary PLY with the per-vertex
// `distance` property the worker writes), coloured by distance to the nearest
// input point, the input points overlaid, orbit controls, wireframe toggle.
// Large meshes are decimated for display by vertex clustering.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

export const MAX_DISPLAY_FACES = 400000;

const SIZES = { char: 1, uchar: 1, int8: 1, uint8: 1, short: 2, ushort: 2, int16: 2, uint16: 2,
  int: 4, uint: 4, int32: 4, uint32: 4, float: 4, float32: 4, double: 8, float64: 8 };

function reader(dv, type) {
  switch (type) {
    case 'char': case 'int8': return (o) => dv.getInt8(o);
    case 'uchar': case 'uint8': return (o) => dv.getUint8(o);
    case 'short': case 'int16': return (o) => dv.getInt16(o, true);
    case 'ushort': case 'uint16': return (o) => dv.getUint16(o, true);
    case 'int': case 'int32': return (o) => dv.getInt32(o, true);
    case 'uint': case 'uint32': return (o) => dv.getUint32(o, true);
    case 'float': case 'float32': return (o) => dv.getFloat32(o, true);
    default: return (o) => dv.getFloat64(o, true);
  }
}

// Binary little-endian PLY: vertices (x, y, z as float64 kept exact, an optional
// `distance`), triangles (fan-split polygons). Returns {positions, values, faces}.
export function parsePly(buffer) {
  const bytes = new Uint8Array(buffer);
  const probe = new TextDecoder('ascii').decode(bytes.subarray(0, Math.min(bytes.length, 4096)));
  const end = probe.indexOf('end_header\n');
  if (!probe.startsWith('ply') || end < 0) throw new Error('not a PLY file');
  const header = probe.slice(0, end).split('\n').map((l) => l.trim().split(/\s+/));
  if (!header.some((l) => l[0] === 'format' && l[1] === 'binary_little_endian')) {
    throw new Error('only binary little-endian PLY is shown');
  }
  const elements = [];
  for (const l of header) {
    if (l[0] === 'element') elements.push({ name: l[1], count: +l[2], props: [] });
    else if (l[0] === 'property' && elements.length) {
      const el = elements[elements.length - 1];
      if (l[1] === 'list') el.props.push({ list: true, countType: l[2], type: l[3], name: l[4] });
      else el.props.push({ type: l[1], name: l[2] });
    }
  }
  const dv = new DataView(buffer);
  let off = end + 'end_header\n'.length;
  const out = { positions: null, values: null, faces: new Uint32Array(0) };
  for (const el of elements) {
    if (el.name === 'vertex') {
      const stride = el.props.reduce((s, p) => s + SIZES[p.type], 0);
      const at = {}; let o = 0;
      for (const p of el.props) { at[p.name] = { o, read: reader(dv, p.type) }; o += SIZES[p.type]; }
      const n = el.count;
      out.positions = new Float64Array(n * 3);
      if (at.distance) out.values = new Float32Array(n);
      for (let i = 0; i < n; i++) {
        const b = off + i * stride;
        out.positions[3 * i] = at.x.read(b + at.x.o);
        out.positions[3 * i + 1] = at.y.read(b + at.y.o);
        out.positions[3 * i + 2] = at.z.read(b + at.z.o);
        if (at.distance) out.values[i] = at.distance.read(b + at.distance.o);
      }
      off += n * stride;
    } else if (el.name === 'face' && el.props.length === 1 && el.props[0].list) {
      const p = el.props[0];
      const rc = reader(dv, p.countType), ri = reader(dv, p.type);
      const cs = SIZES[p.countType], is = SIZES[p.type];
      const tris = [];
      for (let i = 0; i < el.count; i++) {
        const k = rc(off); off += cs;
        const first = ri(off);
        for (let j = 1; j + 1 < k; j++) tris.push(first, ri(off + j * is), ri(off + (j + 1) * is));
        off += k * is;
      }
      out.faces = Uint32Array.from(tris);
    } else {
      throw new Error(`cannot skip PLY element ${el.name}`);
    }
  }
  return out;
}

// [min, max] corners of flat xyz positions
function bounds(p) {
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < p.length; i += 3) for (let a = 0; a < 3; a++) {
    lo[a] = Math.min(lo[a], p[i + a]); hi[a] = Math.max(hi[a], p[i + a]);
  }
  return [lo, hi];
}

// Vertex clustering on a grid, coarser until the mesh has at most maxFaces
// faces: positions are cluster means, values cluster maxima (a decimated mesh
// never looks closer to the points than it is).
export function decimate(mesh, maxFaces = MAX_DISPLAY_FACES) {
  const nf = mesh.faces.length / 3;
  if (nf <= maxFaces) return { ...mesh, decimated: false };
  const p = mesh.positions, n = p.length / 3;
  const [lo, hi] = bounds(p);
  const ext = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) || 1;
  let g = Math.ceil(Math.sqrt(maxFaces / 2) * 1.5);
  for (;;) {
    const cell = ext / g, ids = new Map(), remap = new Uint32Array(n);
    const sum = [], cnt = [], val = [];
    for (let i = 0; i < n; i++) {
      const key = (Math.floor((p[3 * i] - lo[0]) / cell) * (g + 1)
        + Math.floor((p[3 * i + 1] - lo[1]) / cell)) * (g + 1) + Math.floor((p[3 * i + 2] - lo[2]) / cell);
      let id = ids.get(key);
      if (id === undefined) { id = cnt.length; ids.set(key, id); sum.push(0, 0, 0); cnt.push(0); val.push(0); }
      remap[i] = id; cnt[id]++;
      sum[3 * id] += p[3 * i]; sum[3 * id + 1] += p[3 * i + 1]; sum[3 * id + 2] += p[3 * i + 2];
      if (mesh.values) val[id] = Math.max(val[id], mesh.values[i]);
    }
    const faces = [];
    for (let f = 0; f < mesh.faces.length; f += 3) {
      const a = remap[mesh.faces[f]], b = remap[mesh.faces[f + 1]], c = remap[mesh.faces[f + 2]];
      if (a !== b && b !== c && a !== c) faces.push(a, b, c);
    }
    if (faces.length / 3 <= maxFaces || g < 8) {
      const positions = new Float64Array(sum.length);
      for (let id = 0; id < cnt.length; id++) for (let a = 0; a < 3; a++) positions[3 * id + a] = sum[3 * id + a] / cnt[id];
      return { positions, values: mesh.values ? Float32Array.from(val) : null,
        faces: Uint32Array.from(faces), decimated: true };
    }
    g = Math.floor(g * 0.7);
  }
}

export function percentile(values, q) {
  if (!values || !values.length) return 0;
  const s = Float32Array.from(values).sort();
  const x = q * (s.length - 1), i = Math.floor(x), t = x - i;
  return i + 1 < s.length ? s[i] * (1 - t) + s[i + 1] * t : s[i];
}

// stops: [[pos 0..1, [r, g, b] 0..255], ...] (the API's colormap)
export function colourAt(stops, t) {
  t = Math.min(Math.max(t, 0), 1);
  for (let i = 1; i < stops.length; i++) {
    if (t <= stops[i][0]) {
      const [p0, c0] = stops[i - 1], [p1, c1] = stops[i];
      const u = p1 > p0 ? (t - p0) / (p1 - p0) : 0;
      return c0.map((c, k) => (c + (c1[k] - c) * u) / 255);
    }
  }
  return stops[stops.length - 1][1].map((c) => c / 255);
}

export class Viewer {
  constructor(container) {
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.renderer.setClearColor(0x20262e);
    container.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(45, 1, 0.01, 1000);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x404850, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.4);
    sun.position.set(1, 2, 3);
    this.camera.add(sun);
    this.scene.add(this.camera);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.addEventListener('change', () => this.render());
    this.origin = null;
    this.resize = () => {
      const w = container.clientWidth || 640, h = container.clientHeight || 480;
      this.renderer.setSize(w, h, false);
      this.camera.aspect = w / h; this.camera.updateProjectionMatrix(); this.render();
    };
    window.addEventListener('resize', this.resize);
    this.resize();
  }

  // float64 input coordinates -> float32 relative to the mesh's centre (UTM-safe)
  local(positions) {
    const o = this.origin, out = new Float32Array(positions.length);
    for (let i = 0; i < positions.length; i += 3) {
      out[i] = positions[i] - o[0]; out[i + 1] = positions[i + 1] - o[1]; out[i + 2] = positions[i + 2] - o[2];
    }
    return out;
  }

  setMesh(mesh, stops) {
    const p = mesh.positions, n = p.length / 3;
    const [lo, hi] = bounds(p);
    this.origin = lo.map((l, a) => (l + hi[a]) / 2);
    const geom = new THREE.BufferGeometry();
    geom.setAttribute('position', new THREE.BufferAttribute(this.local(p), 3));
    geom.setIndex(new THREE.BufferAttribute(mesh.faces, 1));
    geom.computeVertexNormals();
    this.scale = mesh.values ? percentile(mesh.values, 0.95) : 0;
    const colours = new Float32Array(n * 3).fill(0.8);
    if (mesh.values && stops) {
      for (let i = 0; i < n; i++) {
        const c = colourAt(stops, this.scale > 0 ? mesh.values[i] / this.scale : 0);
        colours[3 * i] = c[0]; colours[3 * i + 1] = c[1]; colours[3 * i + 2] = c[2];
      }
    }
    geom.setAttribute('color', new THREE.BufferAttribute(colours, 3));
    this.material = new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide });
    this.mesh = new THREE.Mesh(geom, this.material);
    this.scene.add(this.mesh);
    geom.computeBoundingSphere();
    const r = geom.boundingSphere.radius || 1;
    this.camera.near = r / 100; this.camera.far = r * 100;
    this.camera.position.set(r * 1.6, -r * 1.9, r * 1.3);
    this.camera.up.set(0, 0, 1);
    this.controls.target.set(0, 0, 0);
    this.camera.updateProjectionMatrix();
    this.controls.update();
    this.render();
  }

  setPoints(positions) {
    const geom = new THREE.BufferGeometry();
    geom.setAttribute('position', new THREE.BufferAttribute(this.local(positions), 3));
    this.points = new THREE.Points(geom, new THREE.PointsMaterial({ color: 0xd8dee6, size: 1, sizeAttenuation: false, transparent: true, opacity: 0.55 }));
    this.scene.add(this.points);
    this.render();
  }

  setWireframe(on) { if (this.material) { this.material.wireframe = on; this.render(); } }
  setPointsVisible(on) { if (this.points) { this.points.visible = on; this.render(); } }
  setColoured(on) {
    if (this.material) { this.material.vertexColors = on; this.material.needsUpdate = true; this.render(); }
  }
  render() { this.renderer.render(this.scene, this.camera); }
  dispose() {
    window.removeEventListener('resize', this.resize);
    this.controls.dispose(); this.renderer.dispose();
    this.renderer.domElement.remove();
  }
}
