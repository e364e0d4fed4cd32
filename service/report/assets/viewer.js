// depfusion report: interactive 3D view of the exported GLB (three.js, vendored).
// Runs from file:// without a server: the GLB comes base64-encoded in the global
// DEPFUSION_GLB (set by model.js), the three.js modules through an import map of data: URLs.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const host = document.getElementById('viewer');
const status = document.getElementById('viewer-status');
const BACKGROUND = 0x1e2a38;

function say(text, state) {
  if (status) status.textContent = text;
  host.dataset.state = state;
}

function decode(b64) {
  if (typeof Uint8Array.fromBase64 === 'function') return Uint8Array.fromBase64(b64).buffer;
  const s = atob(b64);
  const bytes = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) bytes[i] = s.charCodeAt(i);
  return bytes.buffer;
}

const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
renderer.setSize(host.clientWidth, host.clientHeight);
host.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(BACKGROUND);
scene.add(new THREE.AmbientLight(0xffffff, 1.0));
const camera = new THREE.PerspectiveCamera(40, host.clientWidth / host.clientHeight, 1e-3, 1e3);
const draw = () => renderer.render(scene, camera);
window.addEventListener('resize', () => {
  renderer.setSize(host.clientWidth, host.clientHeight);
  camera.aspect = host.clientWidth / host.clientHeight;
  camera.updateProjectionMatrix();
  draw();
});
draw();

if (!window.DEPFUSION_GLB) {
  say('no 3D model in this report', 'missing');
} else {
  say('loading the 3D model ...', 'loading');
  const fail = (err) => { say(`cannot show the 3D model: ${err && err.message ? err.message : err}`, 'error'); draw(); };
  try {
    new GLTFLoader().parse(decode(window.DEPFUSION_GLB), '', show, fail);
  } catch (err) {
    fail(err);  // GLTFLoader throws on data that is neither GLB nor glTF JSON
  }
}

// the view through a camera of the calibration: its centre, viewing direction and up, and the
// half-angle tangents of its image (DEPFUSION_VIEW, world frame, moved like the model's root node)
function throughCamera(view, root, centre, radius) {
  const M = root.matrixWorld;
  const eye = new THREE.Vector3().fromArray(view.eye).applyMatrix4(M);
  const forward = new THREE.Vector3().fromArray(view.forward).transformDirection(M);
  const up = new THREE.Vector3().fromArray(view.up).transformDirection(M);
  const along = centre.clone().sub(eye).dot(forward);
  return { eye, forward, up, distance: Math.max(along, radius / 10) };
}

// the camera's whole image inside the canvas (letterboxed when the aspects differ)
function fitFov() {
  const view = window.DEPFUSION_VIEW || {};
  if (!(view.tan_x > 0 && view.tan_y > 0)) return;
  const tanY = Math.max(view.tan_y, view.tan_x / camera.aspect);
  camera.fov = THREE.MathUtils.radToDeg(2 * Math.atan(tanY));
  camera.updateProjectionMatrix();
}
window.addEventListener('resize', () => { fitFov(); draw(); });

// the toggle between the images' colours and one colour per camera of origin (the thesis'
// composition figures 4.4, 4.11, 4.14, 4.18)
function cameraColours(model, cameras) {
  const colours = new Map(cameras.map((c) => [THREE.PropertyBinding.sanitizeNodeName(c.id), c.colour]));
  const order = [...colours.keys()];
  const parts = [];
  model.traverse((o) => {
    if (!o.isMesh) return;
    let p = o;
    while (p && !colours.has(p.name)) p = p.parent;
    if (p) {  // where two cameras' surfaces overlap, the earlier camera is drawn in front (no z-fighting)
      const k = order.indexOf(p.name);
      const flat = new THREE.MeshBasicMaterial({ color: new THREE.Color(colours.get(p.name)), side: THREE.DoubleSide,
                                                 polygonOffset: true, polygonOffsetFactor: k, polygonOffsetUnits: k });
      parts.push({ mesh: o, image: o.material, flat });
    }
  });
  const bar = document.createElement('div');
  bar.id = 'viewer-tools';
  bar.style.cssText = 'position:absolute;top:6px;left:6px;font:12px system-ui,sans-serif;color:#eee;' +
    'background:rgba(0,0,0,.45);padding:3px 6px;border-radius:3px';
  const button = document.createElement('button');
  button.id = 'colour-toggle';
  const legend = document.createElement('span');
  legend.innerHTML = cameras.map((c) => `<span style="display:inline-block;width:10px;height:10px;` +
    `background:${c.colour};margin:0 3px 0 8px"></span>${c.id.replace(/[<>&]/g, '')}`).join('');
  bar.append(button, legend);
  host.appendChild(bar);
  const set = (byCamera) => {
    for (const p of parts) p.mesh.material = byCamera ? p.flat : p.image;
    host.dataset.colour = byCamera ? 'camera' : 'image';
    button.textContent = byCamera ? 'colour: camera of origin (c)' : 'colour: images (c)';
    legend.style.display = byCamera ? '' : 'none';
    draw();
  };
  button.addEventListener('click', () => set(host.dataset.colour !== 'camera'));
  window.addEventListener('keydown', (ev) => { if (ev.key === 'c') set(host.dataset.colour !== 'camera'); });
  set(/[?&]colour=camera\b/.test(location.search));
}

function show(gltf) {
  const model = gltf.scene;
  scene.add(model);
  const box = new THREE.Box3().setFromObject(model);
  if (box.isEmpty()) { say('the 3D model has no triangles', 'empty'); draw(); return; }
  const centre = box.getCenter(new THREE.Vector3());
  const radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, 1e-9);
  const view = window.DEPFUSION_VIEW || {};
  // the root node, the scene's only node (GLTFLoader renames it depfusion_1: the scene is "depfusion"
  // too); its rotation turns the world frame y-up
  const root = model.children.length === 1 ? model.children[0] : model;
  root.updateMatrixWorld(true);
  let target = centre;
  let distance = radius / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2));
  if (view.eye && view.forward && view.up) {  // open looking through the first main camera
    const through = throughCamera(view, root, centre, radius);
    distance = through.distance;
    camera.up.copy(through.up);
    camera.position.copy(through.eye);
    target = through.eye.clone().addScaledVector(through.forward, distance);
    fitFov();
  } else {
    camera.position.copy(centre).add(new THREE.Vector3(0, 0, distance));
  }
  camera.near = Math.min(distance, radius) / 100; camera.far = (distance + radius) * 100;
  camera.updateProjectionMatrix();
  const controls = new OrbitControls(camera, renderer.domElement);  // after camera.up is set
  controls.target.copy(target);
  controls.update();
  controls.addEventListener('change', draw);
  if (view.cameras && view.cameras.length) cameraColours(model, view.cameras);
  let triangles = 0;
  model.traverse((o) => { if (o.isMesh) triangles += (o.geometry.index ? o.geometry.index.count : o.geometry.attributes.position.count) / 3; });
  say(`${triangles.toLocaleString('en')} triangles, seen from camera ${view.from || ''}; drag to rotate, ` +
      'scroll to zoom, right-drag to pan, c: colour by camera', 'rendered');
  draw();
}
