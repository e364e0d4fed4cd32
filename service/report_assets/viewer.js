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

function show(gltf) {
  const model = gltf.scene;
  scene.add(model);
  const box = new THREE.Box3().setFromObject(model);
  if (box.isEmpty()) { say('the 3D model has no triangles', 'empty'); draw(); return; }
  const centre = box.getCenter(new THREE.Vector3());
  const radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, 1e-9);
  const distance = radius / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2));
  camera.near = distance / 100; camera.far = distance * 100;
  // look from where the main cameras were (DEPFUSION_VIEW, world frame, moved like the model's root node)
  const view = window.DEPFUSION_VIEW || {};
  const root = model.getObjectByName('depfusion') || model;
  root.updateMatrixWorld(true);
  let dir = new THREE.Vector3(0, 0, 1);
  if (view.eye) {
    const eye = new THREE.Vector3().fromArray(view.eye).applyMatrix4(root.matrixWorld);
    if (eye.distanceTo(centre) > 0) dir = eye.sub(centre).normalize();
  }
  if (view.up) {
    const up = new THREE.Vector3().fromArray(view.up).transformDirection(root.matrixWorld);
    if (Math.abs(up.dot(dir)) < 0.99) camera.up.copy(up);
  }
  camera.position.copy(centre).addScaledVector(dir, distance);
  camera.updateProjectionMatrix();
  const controls = new OrbitControls(camera, renderer.domElement);  // after camera.up is set
  controls.target.copy(centre);
  controls.update();
  controls.addEventListener('change', draw);
  let triangles = 0;
  model.traverse((o) => { if (o.isMesh) triangles += (o.geometry.index ? o.geometry.index.count : o.geometry.attributes.position.count) / 3; });
  say(`${triangles.toLocaleString('en')} triangles; drag to rotate, scroll to zoom, right-drag to pan`, 'rendered');
  draw();
}
