// The Edible Caustics page: no build step, talks to /api, three.js vendored under vendor/.
const $ = (id) => document.getElementById(id);
const POLL_MS = 1000;
let pollTimer = null;
let currentJob = null;
let lastPreviewKey = null;
let lossPoints = [];
let viewerShownFor = null;

// ---- errors in plain words -----------------------------------------------------------
function describeError(body, status) {
  const d = body && body.detail;
  if (typeof d === "string") return d;
  if (Array.isArray(d)) {
    return d.map((e) => {
      const field = (e.loc || []).filter((p) => p !== "body").join(".");
      const msg = e.msg || "is not valid";
      return field && !msg.startsWith(field) ? `${field}: ${msg}` : msg;
    }).join("\n");
  }
  if (status === 413) return "The image file is too large.";
  return `The server answered ${status}.`;
}

async function api(path, options = {}) {
  let r;
  try {
    r = await fetch(path, options);
  } catch (e) {
    throw new Error("Cannot reach the server. Is it running?");
  }
  let body = null;
  try { body = await r.json(); } catch (e) { /* not JSON */ }
  if (!r.ok) throw new Error(describeError(body, r.status));
  return body;
}

function showError(el, message) {
  el.textContent = message || "";
  el.hidden = !message;
}

// ---- the form ------------------------------------------------------------------------
async function loadOptions() {
  try {
    const opts = await api("/api/options");
    const box = $("shapes");
    const checked = box.querySelector("input:checked")?.value || "hemisphere";
    box.querySelectorAll("label").forEach((l) => l.remove());
    for (const [name, s] of Object.entries(opts.shapes)) {
      const label = document.createElement("label");
      const nice = name.replace("_", " ").replace(/^./, (c) => c.toUpperCase());
      label.innerHTML = `<input type="radio" name="shape" value="${name}"> ${nice} <small>${s.default_size} mm</small>`;
      label.querySelector("input").checked = name === checked;
      label.dataset.defaultSize = s.default_size;
      label.dataset.hint = s.size_hint;
      box.appendChild(label);
    }
    box.addEventListener("change", updateSizeHint);
    updateSizeHint();
  } catch (e) { /* the static defaults in the page stay */ }
}

function updateSizeHint() {
  const input = document.querySelector('#shapes input:checked');
  const label = input && input.closest("label");
  if (label && label.dataset.defaultSize) {
    $("size_mm").placeholder = `${label.dataset.defaultSize} (${label.dataset.hint})`;
  }
}

$("image").addEventListener("change", () => {
  const f = $("image").files[0];
  const img = $("image-preview");
  if (f) { img.src = URL.createObjectURL(f); img.hidden = false; } else { img.hidden = true; }
});

$("job-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  showError($("form-error"), "");
  if (!$("image").files[0]) { showError($("form-error"), "Choose a picture first."); return; }
  const data = new FormData($("job-form"));
  for (const [k, v] of [...data.entries()]) if (v === "") data.delete(k);  // the preset decides
  $("submit").disabled = true;
  try {
    const job = await api("/api/jobs", { method: "POST", body: data });
    watch(job.id);
  } catch (e) {
    showError($("form-error"), e.message);
  } finally {
    $("submit").disabled = false;
  }
});

// ---- watching a job ------------------------------------------------------------------
function fmtSeconds(s) {
  if (s == null) return "";
  s = Math.round(s);
  return s >= 60 ? `${Math.floor(s / 60)} min ${s % 60} s` : `${s} s`;
}

function watch(id) {
  currentJob = id; lastPreviewKey = null; lossPoints = []; viewerShownFor = null;
  location.hash = `job=${id}`;
  $("job").hidden = false; $("result").hidden = true;
  $("job-id").textContent = id.slice(0, 8);
  $("preview-img").hidden = true;
  $("target-img").src = "data:,";
  if ($("image").files[0]) $("target-img").src = URL.createObjectURL($("image").files[0]);
  showError($("job-error"), "");
  drawLoss();
  clearTimeout(pollTimer);
  poll();
}

async function poll() {
  const id = currentJob;
  let info;
  try {
    info = await api(`/api/jobs/${id}`);
  } catch (e) {
    showError($("job-error"), e.message);
    pollTimer = setTimeout(poll, POLL_MS * 3);
    return;
  }
  if (id !== currentJob) return;
  render(info);
  if (info.status === "queued" || info.status === "running") {
    pollTimer = setTimeout(poll, POLL_MS);
  } else {
    refreshRecent();
  }
}

function render(info) {
  const pct = Math.max(0, Math.min(100, info.percent || 0));
  $("bar").style.width = `${pct}%`;
  let text;
  if (info.status === "queued") {
    text = info.position > 0 ? `Waiting in the queue (${info.position} ahead)` : "Waiting for a worker…";
  } else if (info.status === "running") {
    text = `${info.stage || "starting"} · ${pct.toFixed(0)}%`;
    if (info.iterations) text += ` · iteration ${info.iteration}/${info.iterations}`;
    if (info.loss != null) text += ` · loss ${info.loss.toPrecision(3)}`;
    if (info.eta_s != null) text += ` · about ${fmtSeconds(info.eta_s)} left`;
    if (info.cancel_requested) text += " · cancelling…";
  } else if (info.status === "succeeded") {
    text = `Done${info.elapsed_s ? ` in ${fmtSeconds(info.elapsed_s)}` : ""}.`;
  } else if (info.status === "cancelled") {
    text = "Cancelled.";
  } else {
    text = "The design failed.";
  }
  $("job-status").textContent = text;
  $("job").dataset.status = info.status;
  showError($("job-error"), info.status === "failed" ? info.error : "");
  $("job-notice").textContent = info.notice || ""; $("job-notice").hidden = !info.notice;
  $("cancel").hidden = !(info.status === "queued" || info.status === "running");

  const files = (info.links && info.links.files) || {};
  if (files["target.png"]) $("target-img").src = files["target.png"];
  const key = `${info.iteration}-${info.stage}-${info.status}`;
  if ((files["preview.png"] || files["caustic.png"]) && key !== lastPreviewKey) {
    lastPreviewKey = key;
    const img = new Image();
    img.onload = () => { $("preview-img").src = img.src; $("preview-img").hidden = false; };
    img.src = `${info.links.preview}?t=${Date.now()}`;
    $("preview-caption").textContent = files["caustic.png"] ? "Final caustic (rendered from the jelly mesh)" : "Caustic preview";
  }
  if (info.loss != null && info.iteration != null &&
      (!lossPoints.length || lossPoints[lossPoints.length - 1][0] !== info.iteration)) {
    lossPoints.push([info.iteration, info.loss]);
    drawLoss();
  }
  if (info.status === "succeeded") showResult(info);
}

function drawLoss() {
  const c = $("loss-canvas"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  g.fillStyle = "#7a6a5c"; g.font = "12px system-ui";
  if (lossPoints.length < 2) { g.fillText("The loss curve appears as the design runs.", 20, c.height / 2); return; }
  const xs = lossPoints.map((p) => p[0]), ys = lossPoints.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const px = (x) => 40 + (x - x0) / Math.max(1e-9, x1 - x0) * (c.width - 55);
  const py = (y) => c.height - 25 - (y - y0) / Math.max(1e-12, y1 - y0) * (c.height - 45);
  g.strokeStyle = "#ddd"; g.beginPath(); g.moveTo(40, 10); g.lineTo(40, c.height - 25); g.lineTo(c.width - 10, c.height - 25); g.stroke();
  g.fillText(y1.toPrecision(3), 2, 18); g.fillText(y0.toPrecision(3), 2, c.height - 28);
  g.fillText(`iteration ${x1}`, c.width - 90, c.height - 8);
  g.strokeStyle = "#c2410c"; g.lineWidth = 2; g.beginPath();
  lossPoints.forEach(([x, y], i) => (i ? g.lineTo(px(x), py(y)) : g.moveTo(px(x), py(y))));
  g.stroke();
}

async function showResult(info) {
  const files = info.links.files || {};
  $("result").hidden = false;
  if (files["mold.stl"]) $("dl-mold").href = files["mold.stl"];
  if (files["jelly.stl"]) $("dl-jelly").href = files["jelly.stl"];
  if (files["loss.png"]) {  // the engine's full curve replaces the one drawn from polling
    const c = $("loss-canvas"), img = new Image();
    img.onload = () => { const g = c.getContext("2d"); g.fillStyle = "#fff"; g.fillRect(0, 0, c.width, c.height);
      const s = Math.min(c.width / img.width, c.height / img.height);
      g.drawImage(img, (c.width - img.width * s) / 2, (c.height - img.height * s) / 2, img.width * s, img.height * s); };
    img.src = files["loss.png"];
  }
  if (files["recipe.md"]) {
    try { $("recipe").textContent = await (await fetch(files["recipe.md"])).text(); } catch (e) { /* keep */ }
  }
  if (files["mold.stl"] && viewerShownFor !== info.id) {
    viewerShownFor = info.id;
    showMold(files["mold.stl"]);
  }
}

$("cancel").addEventListener("click", async () => {
  try { render(await api(`/api/jobs/${currentJob}/cancel`, { method: "POST" })); }
  catch (e) { showError($("job-error"), e.message); }
});

// ---- the 3D view of the mold ---------------------------------------------------------
async function showMold(url) {
  const box = $("viewer");
  box.textContent = "Loading the 3D view…";
  let THREE, STLLoader, OrbitControls;
  try {
    THREE = await import("three");
    ({ STLLoader } = await import("three/addons/STLLoader.js"));
    ({ OrbitControls } = await import("three/addons/OrbitControls.js"));
  } catch (e) { box.textContent = "The 3D viewer could not be loaded."; return; }
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (e) { box.textContent = "This browser has no WebGL: download the STL to view it."; return; }
  const w = box.clientWidth || 600, h = box.clientHeight || 380;
  renderer.setSize(w, h);
  box.textContent = ""; box.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf4efe9);
  const camera = new THREE.PerspectiveCamera(40, w / h, 0.1, 5000);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x806040, 1.2));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5); sun.position.set(1, -1, 2); scene.add(sun);
  const geometry = await new Promise((ok, fail) => new STLLoader().load(url, ok, undefined, fail))
    .catch(() => null);
  if (!geometry) { box.textContent = "The mold could not be loaded."; return; }
  geometry.computeVertexNormals(); geometry.computeBoundingBox(); geometry.center();
  const mesh = new THREE.Mesh(geometry, new THREE.MeshStandardMaterial({ color: 0xd9c7b0, roughness: 0.6 }));
  scene.add(mesh);
  const size = geometry.boundingBox.getSize(new THREE.Vector3()).length();
  camera.up.set(0, 0, 1);
  camera.position.set(size * 0.9, -size * 1.1, size * 0.9);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.enableDamping = true;
  box.dataset.loaded = "1";
  (function loop() { controls.update(); renderer.render(scene, camera); requestAnimationFrame(loop); })();
}

// ---- recent jobs ---------------------------------------------------------------------
async function refreshRecent() {
  try {
    const { jobs } = await api("/api/jobs");
    const ul = $("recent-list");
    ul.innerHTML = "";
    if (!jobs.length) { ul.innerHTML = "<li>None yet.</li>"; return; }
    for (const j of jobs.slice(0, 15)) {
      const li = document.createElement("li");
      const a = document.createElement("a");
      a.href = `#job=${j.id}`; a.textContent = j.id.slice(0, 8);
      a.addEventListener("click", (ev) => { ev.preventDefault(); watch(j.id); });
      const when = j.created_at ? new Date(j.created_at * 1000).toLocaleString() : "";
      li.append(a, ` · ${j.params ? j.params.shape.replace("_", " ") : ""} · ${j.status} · ${when}`);
      ul.appendChild(li);
    }
  } catch (e) { /* the list is a convenience */ }
}

loadOptions();
refreshRecent();
const m = location.hash.match(/job=([0-9a-f-]{36})/);
if (m) watch(m[1]);
