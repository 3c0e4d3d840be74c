/* shapegen report: the 3D view of one object (three.js, global THREE).
 * window.SHAPEGEN_MESH (from the object's .mesh.js) holds the watertight mesh, the source mesh
 * (or null) and a subsample of surface points, all in the normalized object frame, quantized
 * to uint16 over [lo, hi] per axis and base64-encoded (see shapegen_data/report/meshdata.py). */
(function () {
  'use strict';

  function bytes(b64) {
    const bin = atob(b64);
    const out = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
    return out.buffer;
  }

  function positions(q) {
    const u = new Uint16Array(bytes(q.data));
    const out = new Float32Array(u.length);
    for (let i = 0; i < u.length; i++) {
      const a = i % 3;
      out[i] = q.lo[a] + (q.hi[a] - q.lo[a]) * (u[i] / 65535);
    }
    return out;
  }

  function indices(q) {
    return q.dtype === 'uint16' ? new Uint16Array(bytes(q.data)) : new Uint32Array(bytes(q.data));
  }

  function meshObject(m, color) {
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(positions(m.positions), 3));
    g.setIndex(new THREE.BufferAttribute(indices(m.indices), 1));
    g.computeVertexNormals();
    const mat = new THREE.MeshStandardMaterial({
      color: color, roughness: 0.75, metalness: 0.0, side: THREE.DoubleSide, flatShading: true,
    });
    return new THREE.Mesh(g, mat);
  }

  function pointsObject(p) {
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(positions(p), 3));
    return new THREE.Points(g, new THREE.PointsMaterial({ color: 0xc0392b, size: 0.012 }));
  }

  function start(container, data) {
    const width = container.clientWidth || 640;
    const height = container.clientHeight || 420;
    const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    renderer.setSize(width, height);
    container.appendChild(renderer.domElement);

    const scene = new THREE.Scene();
    scene.background = new THREE.Color(0xf4f5f7);
    scene.add(new THREE.HemisphereLight(0xffffff, 0x777788, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.8);
    sun.position.set(2, 3, 4);
    scene.add(sun);

    const camera = new THREE.PerspectiveCamera(35, width / height, 0.01, 100);
    const controls = new THREE.OrbitControls(camera, renderer.domElement);

    const parts = {
      watertight: data.watertight ? meshObject(data.watertight, 0x6f9fd8) : null,
      source: data.source ? meshObject(data.source, 0xd9a36b) : null,
      points: data.points ? pointsObject(data.points) : null,
    };
    const order = ['watertight', 'source', 'points'];
    for (const k of order) if (parts[k]) scene.add(parts[k]);

    const boxes = container.parentElement.querySelectorAll('input[data-part]');
    const beside = container.parentElement.querySelector('input[data-layout="beside"]');

    function layout() {
      const shown = order.filter(k => parts[k] && parts[k].visible);
      const sideBySide = beside && beside.checked;
      shown.forEach((k, i) => {
        parts[k].position.set(sideBySide ? (i - (shown.length - 1) / 2) * 1.25 : 0, 0, 0);
      });
      const box = new THREE.Box3();
      for (const k of shown) box.expandByObject(parts[k]);
      if (box.isEmpty()) box.set(new THREE.Vector3(-0.5, -0.5, -0.5), new THREE.Vector3(0.5, 0.5, 0.5));
      const centre = box.getCenter(new THREE.Vector3());
      const size = box.getSize(new THREE.Vector3());
      const t = Math.tan((camera.fov * Math.PI / 180) / 2);
      const fit = 1.15 * Math.max(size.y / 2 / t, size.x / 2 / (t * camera.aspect)) + size.z / 2;
      controls.target.copy(centre);
      camera.position.set(centre.x, centre.y + fit * 0.25, centre.z + fit);
      camera.lookAt(centre);
      controls.update();
      render();
    }

    function render() { renderer.render(scene, camera); }

    boxes.forEach(b => {
      const k = b.getAttribute('data-part');
      if (!parts[k]) { b.disabled = true; b.checked = false; return; }
      parts[k].visible = b.checked;
      b.addEventListener('change', () => { parts[k].visible = b.checked; layout(); });
    });
    if (beside) beside.addEventListener('change', layout);
    controls.addEventListener('change', render);
    layout();
    container.setAttribute('data-ready', '1');
  }

  window.shapegenViewer = function (id) {
    const el = document.getElementById(id);
    if (!el || !window.SHAPEGEN_MESH) return;
    start(el, window.SHAPEGEN_MESH);
  };
})();
