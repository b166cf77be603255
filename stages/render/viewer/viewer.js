// The relightable garment in the browser: the exported glTF (baked PBR textures, the stage
// lights), orbit and zoom, a control per stage light, a spot to drag around the garment, the
// lighting timeline, material swaps and the frame rate. Everything it loads sits beside it.
//
// `window.viewer` is the page's programmatic side (the tests and `pipeline view` use it):
// ready (a promise), setLight, setPattern, setCamera, setShadows, setVariant, setTime,
// pause, resume, renderNow, stats, errors.
import * as THREE from "three";
import { GLTFLoader, OrbitControls } from "three";

const params = new URLSearchParams(location.search);
if (params.has("capture")) document.body.classList.add("capture");
const $ = (id) => document.getElementById(id);
const errors = [];
const MAX_SHADOWED = 4; // point-light shadows are cube maps: a shader has only so many samplers

function fail(message) {
  errors.push(String(message));
  $("status").textContent = String(message);
  $("status").classList.add("error");
}

async function main() {
  const config = await (await fetch("viewer.json")).json();
  document.title = `${config.title} · garment viewer`;
  $("title").textContent = config.title;
  const canvas = $("view");
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.outputColorSpace = THREE.SRGBColorSpace;
  renderer.toneMapping = THREE.NoToneMapping;
  renderer.shadowMap.enabled = true;
  renderer.shadowMap.type = THREE.PCFShadowMap;
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0, 0, 0);
  const centre = new THREE.Vector3(...config.centre);
  const radius = config.radius;
  const camera = new THREE.PerspectiveCamera(40, 1, radius * 0.01, radius * 100);
  const controls = new OrbitControls(camera, canvas);
  controls.target.copy(centre);
  controls.enableDamping = false;

  const gltf = await new GLTFLoader().loadAsync(config.asset);
  scene.add(gltf.scene);
  const garment = gltf.scene.getObjectByName("garment");
  const meshes = [];
  garment.traverse((o) => { if (o.isMesh) { o.castShadow = true; o.receiveShadow = true; meshes.push(o); } });

  // -- lights ---------------------------------------------------------------------------------
  const lights = new Map(); // id -> {light, node, base: {intensity, color}, state: {on, intensity, colour}, home}
  gltf.scene.traverse((o) => {
    if (!o.isLight) return;
    // GLTFLoader makes a light-only node the light itself; the export keeps the id in its extras.
    const id = o.userData.light ?? o.parent?.userData?.light ?? o.name;
    const node = o.userData.light !== undefined || !o.parent?.userData?.light ? o : o.parent;
    o.shadow.bias = -0.0005;
    o.shadow.normalBias = 0.002 * radius;
    o.shadow.mapSize.set(512, 512);
    if (o.shadow.camera) { o.shadow.camera.near = radius * 0.02; o.shadow.camera.far = radius * 50; }
    lights.set(id, { light: o, node, base: { intensity: o.intensity, color: o.color.clone() },
                     home: node.position.clone(), state: { on: true, intensity: 1, colour: [1, 1, 1] } });
  });
  const ids = config.lights.map((l) => l.id).filter((id) => lights.has(id));

  // The spot: a point light of the first stage light's strength, dragged on a sphere around the garment.
  const first = lights.get(ids[0]);
  const spotBase = (first ? first.base.intensity : 1) * (config.spot.intensity_scale ?? 1);
  const spot = new THREE.PointLight(0xffffff, spotBase, 0, 2);
  spot.castShadow = true;
  spot.shadow.mapSize.set(512, 512);
  spot.shadow.camera.near = radius * 0.02;
  spot.shadow.camera.far = radius * 50;
  spot.shadow.bias = -0.0005;
  spot.position.set(...config.spot.position);
  spot.visible = false;
  scene.add(spot);
  const handle = new THREE.Mesh(new THREE.SphereGeometry(radius * 0.02, 16, 12),
                                new THREE.MeshBasicMaterial({ color: 0xffd000 }));
  handle.visible = false;
  scene.add(handle);
  let shadows = true;

  function applyLights() {
    const on = [];
    for (const id of ids) {
      const l = lights.get(id);
      const s = l.state;
      const vis = s.on && s.intensity > 0 && Math.max(...s.colour) > 0;
      l.light.visible = vis;
      l.light.intensity = l.base.intensity * s.intensity;
      l.light.color.setRGB(l.base.color.r * s.colour[0], l.base.color.g * s.colour[1], l.base.color.b * s.colour[2],
                           THREE.LinearSRGBColorSpace);
      if (vis) on.push([l.light.intensity * Math.max(...s.colour), l.light]);
      l.light.castShadow = false;
    }
    on.sort((a, b) => b[0] - a[0]);
    on.slice(0, spot.visible ? MAX_SHADOWED - 1 : MAX_SHADOWED).forEach(([, light]) => { light.castShadow = shadows; });
    spot.castShadow = shadows && spot.visible;
    handle.visible = spot.visible && !document.body.classList.contains("capture");
    handle.position.copy(spot.position);
  }

  // -- cameras --------------------------------------------------------------------------------
  let fixed = null; // a captured camera's intrinsics, or null for the free orbit
  function projection(spec, W, H) {
    const s = Math.min(W / spec.width, H / spec.height);
    const fx = spec.fx * s, fy = spec.fy * s;
    const cx = (spec.cx + 0.5) * s + (W - spec.width * s) / 2, cy = (spec.cy + 0.5) * s + (H - spec.height * s) / 2;
    const n = camera.near, f = camera.far;
    const m = new THREE.Matrix4();
    m.set(2 * fx / W, 0, 1 - 2 * cx / W, 0,
          0, 2 * fy / H, 2 * cy / H - 1, 0,
          0, 0, -(f + n) / (f - n), -2 * f * n / (f - n),
          0, 0, -1, 0);
    return m;
  }
  function size() {
    const W = canvas.clientWidth || innerWidth, H = canvas.clientHeight || innerHeight;
    renderer.setSize(W, H, false);
    $("size").textContent = `${W}×${H}`;
    if (fixed) {
      camera.projectionMatrix.copy(projection(fixed, W, H));
      camera.projectionMatrixInverse.copy(camera.projectionMatrix).invert();
    } else {
      camera.aspect = W / H;
      camera.updateProjectionMatrix();
    }
  }
  function setCamera(which) {
    const spec = typeof which === "string" ? config.cameras.find((c) => c.id === which) : which;
    if (which === "orbit" || !spec) {
      fixed = null;
      controls.enabled = true;
    } else {
      fixed = spec;
      const m = new THREE.Matrix4().fromArray(spec.matrixWorld);
      m.decompose(camera.position, camera.quaternion, camera.scale);
      controls.enabled = false;
    }
    camera.updateMatrixWorld(true);
    size();
    $("camera").value = fixed ? fixed.id || "" : "orbit";
  }
  for (const c of config.cameras) $("camera").add(new Option(c.id, c.id));
  $("camera").addEventListener("change", (e) => setCamera(e.target.value));
  if (config.cameras.length) {
    const m = new THREE.Matrix4().fromArray(config.cameras[0].matrixWorld);
    m.decompose(camera.position, camera.quaternion, camera.scale);
    camera.fov = THREE.MathUtils.radToDeg(2 * Math.atan(config.cameras[0].height / (2 * config.cameras[0].fy)));
  } else {
    camera.position.copy(centre).add(new THREE.Vector3(0, 0, 3 * radius));
  }
  controls.update();
  addEventListener("resize", size);

  // -- timeline -------------------------------------------------------------------------------
  const timeline = config.timeline;
  let playing = false, t0 = 0, tNow = 0;
  function trackState(tr, t) {
    const k = tr.times.length;
    let i = 0, j = 0, u = 0;
    if (k > 1 && t > tr.times[0]) {
      if (t >= tr.times[k - 1]) { i = j = k - 1; }
      else {
        j = tr.times.findIndex((x) => x > t); i = j - 1;
        u = (t - tr.times[i]) / (tr.times[j] - tr.times[i]);
        if (tr.interpolation === "smooth") u = u * u * (3 - 2 * u);
      }
    }
    const mix = (a, b) => a.map((x, c) => (1 - u) * x + u * b[c]);
    return { intensity: (1 - u) * tr.intensity[i] + u * tr.intensity[j], colour: mix(tr.colour[i], tr.colour[j]),
             position: mix(tr.position[i], tr.position[j]) };
  }
  function setTime(t) {
    if (!timeline) return;
    tNow = Math.max(0, Math.min(t, timeline.duration));
    const named = new Set();
    for (const tr of timeline.tracks) {
      const l = lights.get(tr.light);
      if (!l) continue;
      named.add(tr.light);
      const s = trackState(tr, tNow);
      l.state = { on: true, intensity: s.intensity, colour: s.colour };
      if (tr.point) l.node.position.set(...s.position);
      else l.node.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, -1),
                                                new THREE.Vector3(...s.position).normalize().negate());
    }
    for (const id of ids) if (!named.has(id)) lights.get(id).state.on = false;
    $("time").value = String(tNow / timeline.duration);
    $("clock").textContent = `${tNow.toFixed(1)} s`;
    applyLights();
    refreshLightControls();
  }
  if (timeline) {
    $("timeline-name").textContent = `${timeline.name}: ${timeline.tracks.length} lights, ${timeline.duration} s`;
    $("play").addEventListener("click", () => {
      playing = !playing;
      $("play").textContent = playing ? "pause" : "play";
      t0 = performance.now() / 1000 - tNow;
    });
    $("time").addEventListener("input", (e) => { playing = false; $("play").textContent = "play";
                                                  setTime(Number(e.target.value) * timeline.duration); });
  } else {
    $("play").disabled = true;
    $("timeline-name").textContent = "no timeline";
  }

  // -- light controls -------------------------------------------------------------------------
  const controlsOf = new Map();
  const hex = (c) => "#" + c.map((x) => Math.round(Math.max(0, Math.min(1, x)) * 255).toString(16).padStart(2, "0")).join("");
  for (const id of ids) {
    const row = document.createElement("div");
    row.className = "light";
    row.innerHTML = `<input type="checkbox" checked><span>${id}</span><input type="range" min="0" max="3" step="0.01" value="1"><input type="color" value="#ffffff">`;
    const [on, , slider, colour] = row.children;
    on.dataset.light = id; slider.dataset.light = id; colour.dataset.light = id;
    const l = lights.get(id);
    on.addEventListener("change", () => { l.state.on = on.checked; applyLights(); });
    slider.addEventListener("input", () => { l.state.intensity = Number(slider.value); l.state.on = true; on.checked = true; applyLights(); });
    colour.addEventListener("input", () => {
      const c = new THREE.Color(colour.value);
      l.state.colour = [c.r, c.g, c.b]; applyLights();
    });
    controlsOf.set(id, { on, slider, colour });
    $("lights").appendChild(row);
  }
  function refreshLightControls() {
    for (const [id, c] of controlsOf) {
      const s = lights.get(id).state;
      c.on.checked = s.on; c.slider.value = String(s.intensity); c.colour.value = hex(s.colour);
    }
  }
  $("all-on").addEventListener("click", () => { for (const id of ids) lights.get(id).state.on = true; applyLights(); refreshLightControls(); });
  $("all-off").addEventListener("click", () => { for (const id of ids) lights.get(id).state.on = false; applyLights(); refreshLightControls(); });
  $("shadows").addEventListener("change", (e) => { shadows = e.target.checked; applyLights(); });
  $("spot-on").addEventListener("change", (e) => { spot.visible = e.target.checked; applyLights(); });
  $("spot-intensity").addEventListener("input", (e) => { spot.intensity = spotBase * Number(e.target.value); });
  $("spot-colour").addEventListener("input", (e) => { spot.color.set(e.target.value); });

  // Dragging the spot: the pointer's ray meets a sphere around the garment through the spot.
  const ray = new THREE.Raycaster();
  let dragging = false;
  function pointerRay(e) {
    const r = canvas.getBoundingClientRect();
    ray.setFromCamera(new THREE.Vector2(((e.clientX - r.left) / r.width) * 2 - 1, -((e.clientY - r.top) / r.height) * 2 + 1), camera);
  }
  canvas.addEventListener("pointerdown", (e) => {
    if (!spot.visible) return;
    pointerRay(e);
    if (ray.intersectObject(handle).length) { dragging = true; controls.enabled = false; canvas.setPointerCapture(e.pointerId); }
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!dragging) return;
    pointerRay(e);
    const sphere = new THREE.Sphere(centre, spot.position.distanceTo(centre));
    const hit = new THREE.Vector3();
    if (ray.ray.intersectSphere(sphere, hit)) { spot.position.copy(hit); applyLights(); }
  });
  canvas.addEventListener("pointerup", () => { if (dragging) { dragging = false; controls.enabled = !fixed; } });

  // -- materials ------------------------------------------------------------------------------
  const originals = meshes.map((m) => m.material);
  async function setVariant(region, variant) {
    const r = config.regions.findIndex((x) => x.name === region);
    if (r < 0) throw new Error(`no region ${region}`);
    const mesh = meshes[config.regions[r].primitive];
    if (!variant) { mesh.material = originals[config.regions[r].primitive]; return; }
    const v = config.variants.find((x) => x.name === variant);
    if (!v) throw new Error(`no material ${variant}`);
    const material = await gltf.parser.getDependency("material", v.material);
    mesh.material = material;
  }
  if (config.variants.length) {
    $("materials-section").hidden = false;
    for (const region of config.regions) {
      const label = document.createElement("label");
      label.textContent = `${region.name} `;
      const select = document.createElement("select");
      select.add(new Option("as captured", ""));
      for (const v of config.variants) select.add(new Option(`as ${v.name}`, v.name));
      select.addEventListener("change", () => setVariant(region.name, select.value || null).catch(fail));
      label.appendChild(select);
      $("materials").appendChild(label);
    }
  }

  // -- the loop -------------------------------------------------------------------------------
  let paused = params.has("paused");
  const frameTimes = [];
  let frames = 0;
  function frame() {
    if (playing && timeline) {
      let t = performance.now() / 1000 - t0;
      if (t > timeline.duration) { t0 += timeline.duration; t -= timeline.duration; }
      setTime(t);
    }
    if (!fixed) controls.update();
    renderer.render(scene, camera);
    frames += 1;
    const now = performance.now();
    frameTimes.push(now);
    while (frameTimes.length && now - frameTimes[0] > 1000) frameTimes.shift();
    $("fps").textContent = `${frameTimes.length} FPS`;
  }
  function loop() { if (!paused) frame(); requestAnimationFrame(loop); }

  window.viewer = Object.assign(window.viewer, {
    lightIds: () => ids.slice(),
    cameraIds: () => config.cameras.map((c) => c.id),
    config,
    setLight(id, { on = true, intensity = 1, colour = [1, 1, 1] } = {}) {
      const l = lights.get(id);
      if (!l) throw new Error(`no light ${id}`);
      l.state = { on, intensity, colour };
      applyLights(); refreshLightControls();
    },
    setPattern(weights) { // {id: [r, g, b]}: those lights at those RGB weights, all others off
      for (const id of ids) {
        const w = weights[id];
        lights.get(id).state = w ? { on: true, intensity: 1, colour: w } : { on: false, intensity: 1, colour: [1, 1, 1] };
        lights.get(id).node.position.copy(lights.get(id).home);
      }
      applyLights(); refreshLightControls();
    },
    setCamera, setTime, setVariant,
    setShadows(on) { shadows = !!on; $("shadows").checked = shadows; applyLights(); },
    setSpot({ on = true, position = null, intensity = 1, colour = [1, 1, 1] } = {}) {
      spot.visible = on;
      if (position) spot.position.set(...position);
      spot.intensity = spotBase * intensity;
      spot.color.setRGB(...colour, THREE.LinearSRGBColorSpace);
      $("spot-on").checked = on;
      applyLights();
    },
    spot: () => spot.position.toArray(),
    project(p) { // world point → canvas pixel (x right, y down)
      const v = new THREE.Vector3(...p).project(camera);
      return [(v.x + 1) / 2 * canvas.clientWidth, (1 - v.y) / 2 * canvas.clientHeight];
    },
    pause() { paused = true; }, resume() { paused = false; }, renderNow() { frame(); },
    stats: () => ({ fps: frameTimes.length, frames, width: canvas.width, height: canvas.height }),
  });
  if (timeline) setTime(0); else applyLights();
  setCamera(params.get("camera") || "orbit");
  frame();
  $("status").textContent = `${meshes.length} material region(s), ${ids.length} lights, ${config.cameras.length} cameras`;
  requestAnimationFrame(loop);
}

window.viewer = { errors };
window.viewer.ready = main().then(() => true, (e) => { fail(e && e.message ? e.message : e); throw e; });
