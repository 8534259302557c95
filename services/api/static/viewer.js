// 3D view of a job: the decimated model, the registered trim line and the tool axes, from the
// compact scene JSON the server builds (base64 float32 / uint32 arrays). With the path's fit
// to the design the line is coloured by deviation (segments, never across an outlier or a
// missing stretch), outliers are dots and bridged stretches blue.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

function floats(b64) {
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  return new Float32Array(bytes.buffer);
}

function uints(b64) {
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  return new Uint32Array(bytes.buffer);
}

function modelObject(model) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(floats(model.positions), 3));
  if (model.kind === "mesh") {
    geometry.setIndex(new THREE.BufferAttribute(uints(model.indices), 1));
    geometry.computeVertexNormals();
    const material = new THREE.MeshStandardMaterial({ color: 0xe8dccb, roughness: 0.8, side: THREE.DoubleSide });
    return new THREE.Mesh(geometry, material);
  }
  return new THREE.Points(geometry, new THREE.PointsMaterial({ color: 0xd8ccbb, size: 0.25 }));
}

function lineObject(positions, color, closed) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(floats(positions), 3));
  const material = new THREE.LineBasicMaterial({ color, depthTest: false });
  const line = closed ? new THREE.LineLoop(geometry, material) : new THREE.LineSegments(geometry, material);
  line.renderOrder = 2; // drawn over the model so the whole line stays visible
  return line;
}

function colouredSegments(positions, colors) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(floats(positions), 3));
  geometry.setAttribute("color", new THREE.BufferAttribute(floats(colors), 3));
  const material = new THREE.LineBasicMaterial({ vertexColors: true, depthTest: false });
  const line = new THREE.LineSegments(geometry, material);
  line.renderOrder = 2;
  return line;
}

function dots(positions, color, size) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(floats(positions), 3));
  const material = new THREE.PointsMaterial({ color, size, depthTest: false });
  const points = new THREE.Points(geometry, material);
  points.renderOrder = 3;
  return points;
}

function trimLine(scene) {
  const group = new THREE.Group();
  if (scene.curve.segments) {
    group.add(colouredSegments(scene.curve.segments, scene.curve.colors));
  } else {
    group.add(lineObject(scene.curve.positions, 0xff3b30, true));
  }
  if (scene.outliers && scene.outliers.n) group.add(dots(scene.outliers.positions, 0xff00ff, 1.2));
  if (scene.bridges && scene.bridges.n) {
    const bridge = lineObject(scene.bridges.positions, 0x3d7bff, false);
    bridge.material.linewidth = 2;
    group.add(bridge);
  }
  return group;
}

async function start(container) {
  const response = await fetch(container.dataset.scene, { credentials: "same-origin" });
  if (!response.ok) {
    const problem = await response.json().catch(() => ({}));
    container.innerHTML = "";
    const p = document.createElement("p");
    p.className = "sub";
    p.textContent = "No 3D view: " + (problem.detail || "HTTP " + response.status);
    container.append(p);
    container.dataset.state = "unavailable";
    return;
  }
  const scene = await response.json();
  const width = container.clientWidth || 640;
  const height = container.clientHeight || 420;
  // preserveDrawingBuffer: the pixels can be read back (screenshots, tests).
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(width, height);
  renderer.setClearColor(0x1d2330);
  container.innerHTML = "";
  container.append(renderer.domElement);

  const world = new THREE.Scene();
  world.add(new THREE.HemisphereLight(0xffffff, 0x445566, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 1.8);
  world.add(sun);
  world.add(modelObject(scene.model));
  if (scene.curve) world.add(trimLine(scene));
  if (scene.tool_axes) world.add(lineObject(scene.tool_axes.positions, 0x34c8ff, false));

  const lo = new THREE.Vector3(...scene.bounds.min);
  const hi = new THREE.Vector3(...scene.bounds.max);
  const center = lo.clone().add(hi).multiplyScalar(0.5);
  const size = hi.clone().sub(lo).length();
  const camera = new THREE.PerspectiveCamera(40, width / height, size / 100, size * 10);
  camera.up.set(0, 0, 1);
  camera.position.copy(center).add(new THREE.Vector3(0.2, -0.9, 0.9).multiplyScalar(size * 0.9));
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.copy(center);
  controls.update();

  function render() {
    sun.position.copy(camera.position);
    renderer.render(world, camera);
  }
  controls.addEventListener("change", render);
  new ResizeObserver(() => {
    const w = container.clientWidth, h = container.clientHeight;
    if (!w || !h) return;
    renderer.setSize(w, h);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    render();
  }).observe(container);
  render();
  container.dataset.state = "rendered";
  container.dataset.triangles = String(scene.model.n_triangles || 0);
  container.dataset.outliers = String((scene.outliers && scene.outliers.n) || 0);
  container.dataset.bridged = String((scene.bridges && scene.bridges.n) || 0);
}

const container = document.getElementById("viewer");
if (container) {
  start(container).catch((err) => {
    container.dataset.state = "error";
    container.textContent = "3D view failed: " + err;
  });
}
