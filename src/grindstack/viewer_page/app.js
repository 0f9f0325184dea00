// grindstack viewer: the page's own script (inlined after the three.js bundle).
// Everything is in the specimen's frame, in mm: x = column, y = row of the registered
// slices, z = grinding depth. The camera's "up" is -z (the block's top, where grinding
// started, is up on the screen); the orthographic camera keeps the scale bar true.
(function () {
  'use strict';
  const { THREE, OrbitControls, GLTFLoader } = window.THREE_GS;
  const META = JSON.parse(document.getElementById('gs-meta').textContent);
  const api = { ready: false, errors: [], objects: {}, photo: null, measurements: [], readyMs: null };
  window.gsViewer = api;
  const errBox = document.getElementById('gs-error');
  function fail(msg) { api.errors.push(String(msg)); errBox.textContent += String(msg) + '\n'; }
  window.addEventListener('error', (e) => fail(e.message));
  window.addEventListener('unhandledrejection', (e) => fail(e.reason));

  // ------------------------------------------------------------------ scene
  const host = document.getElementById('gs-view');
  const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.localClippingEnabled = true;
  renderer.setClearColor(0x0d0d0f, 1);
  host.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  const camera = new THREE.OrthographicCamera(-1, 1, 1, -1, -1e5, 1e5);
  camera.up.set(0, 0, -1);
  scene.add(camera);
  // Studio lighting that shows relief, as in the turntable: a key light above one side, a
  // softer fill from the other, a rim light from behind, all turning with the camera.
  const key = new THREE.DirectionalLight(0xffffff, 1.7); key.position.set(-1, 1.2, 1.0);
  const fill = new THREE.DirectionalLight(0xdfe6ff, 0.45); fill.position.set(1.3, -0.2, 0.8);
  const rim = new THREE.DirectionalLight(0xffffff, 1.2); rim.position.set(0.2, 1, -1.5);
  const aim = new THREE.Object3D();  // the lights shine towards the camera's own origin
  camera.add(key, fill, rim, aim);
  for (const light of [key, fill, rim]) light.target = aim;
  scene.add(new THREE.HemisphereLight(0xf0f0ff, 0x202018, 0.2));

  const bbMin = new THREE.Vector3(...META.bbox_mm[0]);
  const bbMax = new THREE.Vector3(...META.bbox_mm[1]);
  const centre = bbMin.clone().add(bbMax).multiplyScalar(0.5);
  const radius = Math.max(bbMax.clone().sub(bbMin).length() / 2, 1e-3);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.enableDamping = false;
  controls.addEventListener('change', requestRender);
  // While the view turns, objects are drawn from their lighter "orbit" copies (viewer.orbit_faces),
  // so the page stays fluid with software WebGL; the full detail comes back when it stops.
  let moving = false;
  function showDetail() {
    for (const o of Object.values(api.objects)) {
      o.mesh.visible = o.on && !(moving && o.proxy);
      if (o.proxy) o.proxy.visible = o.on && moving;
    }
  }
  controls.addEventListener('start', () => { moving = true; showDetail(); });
  controls.addEventListener('end', () => { moving = false; showDetail(); requestRender(); });

  const clipPlane = new THREE.Plane(new THREE.Vector3(0, 0, 1), 0);
  let cutOn = false;

  // ------------------------------------------------------------------ helpers
  function b64bytes(text) {
    const bin = atob(text.trim());
    const out = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
    return out;
  }
  async function inflate(bytes) {
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream('deflate'));
    return await new Response(stream).arrayBuffer();
  }
  function size() {
    const w = host.clientWidth || 800, h = host.clientHeight || 600;
    return [w, h];
  }
  let pending = false;
  function requestRender() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => { pending = false; render(); });
  }
  function render() {
    renderer.render(scene, camera);
    updateScaleBar();
  }
  function resize() {
    const [w, h] = size();
    renderer.setSize(w, h, false);
    const aspect = w / h;
    const half = radius * 0.9;  // the bounding sphere, a little cropped at worst
    camera.left = -half * aspect; camera.right = half * aspect; camera.top = half; camera.bottom = -half;
    camera.updateProjectionMatrix();
    requestRender();
  }
  window.addEventListener('resize', resize);

  // ------------------------------------------------------------------ views
  function setView(dir, up, target = centre, zoom = 1) {
    controls.target.copy(target);
    camera.up.copy(up);
    camera.position.copy(target).addScaledVector(dir.clone().normalize(), radius * 4);
    camera.zoom = zoom;
    camera.lookAt(target);
    camera.updateProjectionMatrix();
    // OrbitControls keeps the up axis it was made with: rebuild its orbit basis
    controls._quat = new THREE.Quaternion().setFromUnitVectors(camera.up, new THREE.Vector3(0, 1, 0));
    controls._quatInverse = controls._quat.clone().invert();
    controls.update();
    requestRender();
  }
  function resetView() { setView(new THREE.Vector3(0.55, 0.85, -0.75), new THREE.Vector3(0, 0, -1)); }
  // looking along +z from above the block, x to the right and y down: as the photos
  // framed on the model and the photos together
  function photoView() {
    const box = new THREE.Box3(bbMin.clone(), bbMax.clone());
    for (const ly of layers) {
      const [x0, y0, x1, y1] = ly.L.extent_mm;
      for (const [x, y] of [[x0, y0], [x1, y0], [x0, y1], [x1, y1]]) box.expandByPoint(new THREE.Vector3(x, y, 0).applyMatrix4(ly.m));
    }
    const c = box.getCenter(new THREE.Vector3()); c.z = centre.z;
    const s = box.getSize(new THREE.Vector3());
    const zoom = 0.96 * Math.min((camera.right - camera.left) / s.x, (camera.top - camera.bottom) / s.y);
    setView(new THREE.Vector3(0, 0, -1), new THREE.Vector3(0, -1, 0), c, zoom);
  }
  document.getElementById('gs-reset').onclick = resetView;
  document.getElementById('gs-top').onclick = photoView;
  api.resetView = resetView; api.photoView = photoView;
  api.setView = (dir, up, zoom = 1) => setView(new THREE.Vector3(...dir), new THREE.Vector3(...up), centre, zoom);

  // ------------------------------------------------------------------ axes
  function label(text, pos, colour) {
    const c = document.createElement('canvas'); c.width = 256; c.height = 64;
    const g = c.getContext('2d'); g.font = '28px sans-serif'; g.fillStyle = colour; g.fillText(text, 4, 40);
    const tex = new THREE.CanvasTexture(c); tex.colorSpace = THREE.SRGBColorSpace;
    const s = new THREE.Sprite(new THREE.SpriteMaterial({ map: tex, depthTest: false, transparent: true }));
    s.position.copy(pos); s.scale.set(radius * 0.36, radius * 0.09, 1); s.center.set(0, 0.5);
    return s;
  }
  function addAxes() {
    const len = radius * 0.45, o = bbMin.clone();
    const axes = [['x (mm)', new THREE.Vector3(1, 0, 0), '#ff8f6b'], ['y (mm)', new THREE.Vector3(0, 1, 0), '#8fe08f'],
      ['z depth (mm)', new THREE.Vector3(0, 0, 1), '#8fb8ff']];
    const group = new THREE.Group();
    for (const [name, d, col] of axes) {
      const end = o.clone().addScaledVector(d, len);
      const geo = new THREE.BufferGeometry().setFromPoints([o, end]);
      group.add(new THREE.Line(geo, new THREE.LineBasicMaterial({ color: col })));
      group.add(label(name, end, col));
    }
    scene.add(group);
    document.getElementById('gs-frame').textContent = 'frame: ' + META.frame;
  }

  // ------------------------------------------------------------------ scale bar
  const bar = document.getElementById('gs-scalebar');
  function niceLength(mm) {
    const p = Math.pow(10, Math.floor(Math.log10(mm)));
    for (const m of [5, 2, 1]) if (m * p <= mm) return m * p;
    return p;
  }
  function pxPerMm() {
    const h = renderer.domElement.clientHeight || size()[1];
    return h * camera.zoom / (camera.top - camera.bottom);
  }
  function updateScaleBar() {
    const ppm = pxPerMm();
    const mm = niceLength(140 / ppm);
    bar.firstElementChild.style.width = (mm * ppm).toFixed(1) + 'px';
    bar.lastElementChild.textContent = (mm >= 1 ? mm.toString() : mm.toPrecision(1)) + ' mm';
    api.scaleBar = { mm: mm, px: mm * ppm };
  }
  api.pxPerMm = pxPerMm;

  // ------------------------------------------------------------------ objects and layer list
  function material(colour) {
    // Lambert (diffuse) shading: relief from the lights, and fast to compile and draw with software WebGL
    return new THREE.MeshLambertMaterial({ color: new THREE.Color(colour),
      side: THREE.FrontSide, clippingPlanes: [], clipShadows: true });
  }
  function layerRow(name, obj) {
    const row = document.createElement('div'); row.className = 'gs-row';
    const vis = document.createElement('input'); vis.type = 'checkbox'; vis.checked = true; vis.id = 'gs-vis-' + name;
    const lab = document.createElement('label'); lab.htmlFor = vis.id; lab.textContent = name;
    const col = document.createElement('input'); col.type = 'color'; col.value = obj.colour;
    const op = document.createElement('input'); op.type = 'range'; op.min = 0.05; op.max = 1; op.step = 0.05;
    op.value = 1; op.title = 'opacity';
    vis.onchange = () => api.setVisible(name, vis.checked);
    col.oninput = () => { obj.mesh.material.color.set(col.value); requestRender(); };  // shared by the orbit copy
    op.oninput = () => api.setOpacity(name, Number(op.value));
    row.append(vis, col, lab, op);
    document.getElementById('gs-layers').append(row);
    obj.inputs = { vis, col, op };
  }
  api.setVisible = (name, on) => {
    const o = api.objects[name]; o.on = on; o.inputs.vis.checked = on; showDetail(); requestRender();
  };
  api.setOpacity = (name, a) => {
    const o = api.objects[name], m = o.mesh.material;
    m.opacity = a; m.transparent = a < 1; m.depthWrite = a >= 1; o.inputs.op.value = a;
    o.mesh.renderOrder = a < 1 ? 1 : 0; if (o.proxy) o.proxy.renderOrder = o.mesh.renderOrder;
    m.needsUpdate = true; requestRender();
  };
  async function loadObjects() {
    const buf = await inflate(b64bytes(document.getElementById('gs-glb').textContent));
    const gltf = await new Promise((ok, no) => new GLTFLoader().parse(buf, '', ok, no));
    const byName = {};
    gltf.scene.traverse((n) => { if (n.isMesh) byName[n.name || n.parent.name] = n; });
    let i = 0;
    for (const info of META.objects) {
      const src = byName[info.name] || Object.values(byName)[i];
      const mesh = new THREE.Mesh(src.geometry, material(info.colour));
      mesh.name = info.name;  // the glTF node's mm -> m scale and z-up rotation are not applied
      scene.add(mesh);
      let proxy = null;
      if (info.orbit_faces && byName[info.name + '@orbit']) {
        proxy = new THREE.Mesh(byName[info.name + '@orbit'].geometry, mesh.material);
        proxy.visible = false; scene.add(proxy);
      }
      api.objects[info.name] = { mesh, proxy, on: true, colour: info.colour, faces: info.faces };
      layerRow(info.name, api.objects[info.name]);
      i++;
    }
  }

  // ------------------------------------------------------------------ grinding plane and photos
  const layers = META.layers.map((L, li) => {
    const m = new THREE.Matrix4().fromArray(L.matrix_mm.flat()).transpose();  // row-major in the file
    const group = new THREE.Group(); group.matrixAutoUpdate = false; group.matrix.copy(m);
    const [x0, y0, x1, y1] = L.extent_mm;
    const geo = new THREE.PlaneGeometry(x1 - x0, y1 - y0);
    // image row 0 at y0: flip v so the photo is not mirrored in y
    const uv = geo.attributes.uv; for (let k = 0; k < uv.count; k++) uv.setY(k, 1 - uv.getY(k));
    // drawn just in front of the cut surface, from whichever side it is seen
    const mat = new THREE.MeshBasicMaterial({ color: 0xffffff, side: THREE.DoubleSide, transparent: false,
      polygonOffset: true, polygonOffsetFactor: -2, polygonOffsetUnits: -8 });
    const plane = new THREE.Mesh(geo, mat); plane.position.set((x0 + x1) / 2, (y0 + y1) / 2, 0);
    plane.visible = false; group.add(plane); scene.add(group);
    return { L, li, m, group, plane, cache: new Map(), k: -1 };
  });
  function texture(layer, img) {
    if (layer.cache.has(img)) return Promise.resolve(layer.cache.get(img));
    return new Promise((ok, no) => {
      const el = document.getElementById(`gs-img-${layer.li}-${img}`);
      const image = new Image();
      image.onload = () => {
        const t = new THREE.Texture(image); t.colorSpace = THREE.SRGBColorSpace; t.needsUpdate = true;
        layer.cache.set(img, t); ok(t);
      };
      image.onerror = () => no(new Error('slice photo ' + img + ' cannot be decoded'));
      image.src = 'data:image/jpeg;base64,' + el.textContent.trim();
    });
  }
  // depth range (page z, mm) covered by the photo layers
  function depthRange() {
    let lo = Infinity, hi = -Infinity;
    for (const ly of layers) {
      for (const k of [0, ly.L.n_positions - 1]) {
        const z = new THREE.Vector3(0, 0, k * ly.L.spacing_mm).applyMatrix4(ly.m).z;
        lo = Math.min(lo, z); hi = Math.max(hi, z);
      }
    }
    if (!isFinite(lo)) { lo = bbMin.z; hi = bbMax.z; }
    return [lo, hi];
  }
  async function showDepth(d) {
    clipPlane.constant = -d;
    const shown = [];
    for (const ly of layers) {
      const e = ly.m.elements;  // column-major: e[10] = m_zz, e[14] = t_z
      const zAligned = Math.abs(e[2]) < 1e-6 && Math.abs(e[6]) < 1e-6 && Math.abs(Math.abs(e[10]) - 1) < 1e-6;
      const local = (d - e[14]) / e[10];
      const k = Math.round(local / ly.L.spacing_mm);
      // a run's photos show within half a slice of its first and last slice only
      const inside = zAligned && cutOn && k >= 0 && k < ly.L.n_positions &&
        Math.abs(local - k * ly.L.spacing_mm) <= ly.L.spacing_mm / 2 + 1e-9;
      ly.plane.visible = false;
      if (!inside) { ly.k = -1; continue; }
      ly.k = k;
      ly.plane.position.z = local;
      const t = await texture(ly, ly.L.image_of_position[k]);
      if (ly.k !== k) continue;  // the slider moved on meanwhile
      ly.plane.material.map = t; ly.plane.material.needsUpdate = true; ly.plane.visible = cutOn;
      shown.push({ layer: ly.L.name, position: k, slice: ly.L.slice_names[k], depth_mm: k * ly.L.spacing_mm });
    }
    api.photo = shown.length ? shown : null;
    const txt = `depth ${d.toFixed(3)} mm` + (shown.length ? ' · ' + shown.map((s) => `${s.layer}: slice ${s.slice} (#${s.position})`).join(', ') : '');
    document.getElementById('gs-depth-label').textContent = txt;
    requestRender();
    return api.photo;
  }
  const depthInput = document.getElementById('gs-depth');
  const cutInput = document.getElementById('gs-cut');
  function applyCut() {
    cutOn = cutInput.checked;
    for (const o of Object.values(api.objects)) o.mesh.material.clippingPlanes = cutOn ? [clipPlane] : [];
    for (const o of Object.values(api.objects)) o.mesh.material.needsUpdate = true;
    return showDepth(Number(depthInput.value));
  }
  cutInput.onchange = applyCut;
  depthInput.oninput = () => { if (!cutInput.checked) cutInput.checked = true; applyCut(); };
  api.setCut = (on, depthMm) => {
    cutInput.checked = on;
    if (depthMm !== undefined) depthInput.value = depthMm;
    return applyCut();
  };

  // ------------------------------------------------------------------ measuring
  const raycaster = new THREE.Raycaster();
  let measuring = false, picks = [];
  const marks = new THREE.Group(); scene.add(marks);
  const mButton = document.getElementById('gs-measure');
  const mOut = document.getElementById('gs-measure-out');
  mButton.onclick = () => { measuring = !measuring; mButton.classList.toggle('on', measuring); picks = []; };
  document.getElementById('gs-measure-clear').onclick = () => {
    marks.clear(); picks = []; api.measurements = []; mOut.textContent = 'cleared'; requestRender();
  };
  function pick(clientX, clientY) {
    const r = renderer.domElement.getBoundingClientRect();
    const ndc = new THREE.Vector2(((clientX - r.left) / r.width) * 2 - 1, -((clientY - r.top) / r.height) * 2 + 1);
    raycaster.setFromCamera(ndc, camera);
    const targets = Object.values(api.objects).filter((o) => o.on).map((o) => o.mesh);
    const hits = raycaster.intersectObjects(targets, false)
      .filter((h) => !cutOn || h.point.z >= -clipPlane.constant - 1e-9);
    return hits.length ? hits[0].point.clone() : null;
  }
  function addMark(p) {
    const s = new THREE.Mesh(new THREE.SphereGeometry(radius * 0.012, 12, 8),
      new THREE.MeshBasicMaterial({ color: 0xffe14d, depthTest: false }));
    s.position.copy(p); s.renderOrder = 5; marks.add(s);
  }
  let down = null;
  renderer.domElement.addEventListener('pointerdown', (e) => { down = [e.clientX, e.clientY]; });
  renderer.domElement.addEventListener('pointerup', (e) => {
    if (!measuring || !down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4) return;
    const p = pick(e.clientX, e.clientY);
    if (!p) { mOut.textContent = 'no surface there'; return; }
    picks.push(p); addMark(p);
    if (picks.length === 2) {
      const d = picks[0].distanceTo(picks[1]);
      const geo = new THREE.BufferGeometry().setFromPoints(picks);
      const line = new THREE.Line(geo, new THREE.LineBasicMaterial({ color: 0xffe14d, depthTest: false }));
      line.renderOrder = 5; marks.add(line);
      api.measurements.push({ a: picks[0].toArray(), b: picks[1].toArray(), mm: d });
      mOut.textContent = `${d.toFixed(2)} mm`;
      picks = [];
    } else {
      mOut.textContent = `first point (${p.x.toFixed(2)}, ${p.y.toFixed(2)}, ${p.z.toFixed(2)}) mm`;
    }
    requestRender();
  });
  api.setMeasuring = (on) => { measuring = on; mButton.classList.toggle('on', on); picks = []; };
  // screen position (CSS px, page coordinates) of a point in mm: for tests and scripting
  api.project = (x, y, z) => {
    const v = new THREE.Vector3(x, y, z).project(camera);
    const r = renderer.domElement.getBoundingClientRect();
    return [r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height];
  };

  // ------------------------------------------------------------------ pictures
  function savePng(scale) {
    const [w, h] = size();
    renderer.setPixelRatio(scale); renderer.setSize(w, h, false);
    renderer.render(scene, camera);
    const url = renderer.domElement.toDataURL('image/png');
    renderer.setPixelRatio(1); renderer.setSize(w, h, false); render();
    const a = document.createElement('a');
    a.href = url; a.download = `${META.title}${scale > 1 ? '@2x' : ''}.png`;
    document.body.append(a); a.click(); a.remove();
    return url;
  }
  document.getElementById('gs-png1').onclick = () => savePng(1);
  document.getElementById('gs-png2').onclick = () => savePng(2);
  api.savePng = savePng;

  // frames per second while orbiting (a full turn in `frames` frames)
  // (each frame drawn and finished before the next; the page's own loop draws on demand)
  api.orbitFps = (frames, detail = 'orbit') => new Promise((ok) => {
    const gl = renderer.getContext();
    moving = detail === 'orbit'; showDetail();
    const start = performance.now();
    for (let i = 0; i < frames; i++) {
      const a = (2 * Math.PI * i) / frames;
      camera.position.copy(centre).add(new THREE.Vector3(Math.cos(a) * radius * 4, Math.sin(a) * radius * 4, -radius * 2));
      camera.lookAt(centre); renderer.render(scene, camera);
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));  // wait for the frame
    }
    const s = (performance.now() - start) / 1000;
    moving = false; showDetail();
    resetView();
    ok(frames / s);
  });

  // ------------------------------------------------------------------ start
  async function start() {
    resize();
    await loadObjects();
    addAxes();
    const [lo, hi] = depthRange();
    depthInput.min = lo; depthInput.max = hi; depthInput.step = Math.max(1e-6, (hi - lo) / 1000);
    depthInput.value = (lo + hi) / 2;
    document.getElementById('gs-depth-label').textContent = `depth ${lo.toFixed(2)} … ${hi.toFixed(2)} mm`;
    resetView();
    render();
    const faces = META.objects.reduce((s, o) => s + o.faces, 0);
    document.getElementById('gs-status').textContent =
      `${META.objects.length} object(s), ${faces.toLocaleString('en')} faces; ` +
      `${META.layers.reduce((s, l) => s + l.n_positions, 0)} slice photo(s)`;
    api.depthRange = [lo, hi];
    api.readyMs = performance.now();  // since the navigation started
    api.ready = true;
    document.documentElement.dataset.ready = 'true';
    document.title = META.title + ' — grindstack viewer (ready)';
  }
  start().catch((e) => { fail(e && e.stack || e); document.documentElement.dataset.ready = 'error'; });
})();
