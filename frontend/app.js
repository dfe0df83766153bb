// The Edible Caustics page: no build step, talks to /api, three.js vendored under vendor/.
import { renderMarkdown } from "./markdown.js";

const $ = (id) => document.getElementById(id);
const POLL_MS = 1000;
const STORE = "edible-caustics:jobs";   // [{id, token, created}] of this browser's jobs
const KEY_STORE = "edible-caustics:api-key";
let options = null;

// ---- this browser's jobs and their tokens ----------------------------------------------
function myJobs() {
  try { return JSON.parse(localStorage.getItem(STORE) || "[]"); } catch (e) { return []; }
}
function saveJobs(jobs) { localStorage.setItem(STORE, JSON.stringify(jobs.slice(0, 50))); }
function rememberJob(id, token) {
  saveJobs([{ id, token, created: Date.now() }, ...myJobs().filter((j) => j.id !== id)]);
}
function forgetJob(id) { saveJobs(myJobs().filter((j) => j.id !== id)); }
function tokenFor(id) { const j = myJobs().find((x) => x.id === id); return j ? j.token : null; }
function apiKey() { return localStorage.getItem(KEY_STORE) || ""; }
// The secret that reaches a job: its token, or else the API key that owns it. It travels in
// the Authorization header only, never in a URL: links and images use the short-lived links
// the job's status gives, each signed for one file (refreshed while the page shows the job).
function secretFor(id) { return tokenFor(id) || apiKey(); }
const LINK_REFRESH_MS = 5 * 60 * 1000;
const plain = (url) => (url || "").split("?")[0];
function authHeaders(id) {
  const t = id ? secretFor(id) : apiKey();
  return t ? { Authorization: `Bearer ${t}` } : {};
}
let pollTimer = null;
let currentJob = null;
let lastPreviewKey = null;
let lossPoints = [];
let viewerShownFor = null;
let shown = new Map();  // file name -> the URL shown for it, for the current job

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
  if (status === 404) return "This job is not known here (it expired, was deleted, or belongs to another browser).";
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

// ---- the form: made from /api/options, i.e. from the DesignParams model -----------------
const FIXED = new Set(["shape", "size_mm", "preset", "printer", "tag"]);  // have their own controls

async function loadOptions() {
  try {
    options = await api("/api/options");
  } catch (e) { return; /* the static defaults in the page stay */ }
  const box = $("shapes");
  const checked = box.querySelector("input:checked")?.value || "hemisphere";
  box.querySelectorAll("label").forEach((l) => l.remove());
  for (const [name, s] of Object.entries(options.shapes)) {
    const label = document.createElement("label");
    const input = document.createElement("input");
    input.type = "radio"; input.name = "shape"; input.value = name; input.checked = name === checked;
    const small = document.createElement("small"); small.textContent = `${s.default_size} mm`;
    label.append(input, ` ${name.replace("_", " ").replace(/^./, (c) => c.toUpperCase())} `, small);
    label.dataset.defaultSize = s.default_size;
    label.dataset.hint = s.size_hint;
    box.appendChild(label);
  }
  box.addEventListener("change", () => { updateSizeHint(); updatePlaceholders(); });
  updateSizeHint();

  const printer = $("printer");
  printer.innerHTML = "";
  for (const [name, p] of Object.entries(options.printers || {})) {
    const o = document.createElement("option");
    o.value = name; o.textContent = name; o.title = p.summary;
    o.selected = name === options.defaults.printer;
    printer.appendChild(o);
  }
  printer.addEventListener("change", updatePrinter);
  updatePrinter();

  const grid = $("advanced");
  grid.innerHTML = "";
  for (const f of options.fields) {
    if (FIXED.has(f.name)) continue;
    const label = document.createElement("label");
    label.title = f.description;
    label.append(`${f.name.replaceAll("_", " ")} `);
    let input;
    if (f.kind === "choice" || f.kind === "boolean") {
      input = document.createElement("select");
      const values = f.kind === "boolean" ? ["true", "false"] : f.choices;
      for (const v of ["", ...values]) {
        const o = document.createElement("option");
        o.value = v; o.textContent = v || "(preset)";
        input.appendChild(o);
      }
    } else {
      input = document.createElement("input");
      input.type = f.kind === "dims" ? "text" : "number";
      if (f.kind !== "dims") {
        input.step = f.kind === "integer" ? "1" : "any";
        if (f.minimum != null) input.min = f.minimum;
        if (f.maximum != null) input.max = f.maximum;
      }
    }
    input.name = f.name;
    label.appendChild(input);
    grid.appendChild(label);
  }
  $("preset").addEventListener("change", updatePlaceholders);
  updatePlaceholders();
}

function updatePlaceholders() {
  if (!options) return;
  const preset = $("preset").value;
  const shape = document.querySelector('#shapes input:checked')?.value || "hemisphere";
  // the preset's values for the chosen shape (the cube, the prism and the half-cylinder
  // take a finer heightmap)
  const p = {...(options.presets[preset] || options.defaults),
             ...(((options.shape_presets || {})[preset] || {})[shape] || {})};
  for (const el of $("advanced").querySelectorAll("input, select")) {
    const v = p[el.name];
    const shown = v == null ? "default" : Array.isArray(v) ? v.join("x") : String(v);
    if (el.tagName === "INPUT") el.placeholder = shown;
    else el.options[0].textContent = `(preset: ${shown})`;
  }
}

function updatePrinter() {
  const p = options && options.printers && options.printers[$("printer").value];
  $("printer-summary").textContent = p ? p.summary : "";
}

function updateSizeHint() {
  const input = document.querySelector('#shapes input:checked');
  const label = input && input.closest("label");
  if (label && label.dataset.defaultSize) {
    $("size_mm").placeholder = `${label.dataset.defaultSize} (${label.dataset.hint})`;
  }
}

$("api-key").value = apiKey();
$("api-key").addEventListener("change", () => {
  const v = $("api-key").value.trim();
  if (v) localStorage.setItem(KEY_STORE, v); else localStorage.removeItem(KEY_STORE);
});

$("image").addEventListener("change", () => {
  const f = $("image").files[0];
  const img = $("image-preview");
  if (f) {
    img.onload = () => previewTag();  // the picture's aspect sets the code's room beside it
    img.src = URL.createObjectURL(f); img.hidden = false;
  } else { img.hidden = true; previewTag(); }
});

// ---- the edible tag: its code previewed for this jelly before the design starts ----------
let tagTimer = null;
let tagRequest = 0;
function previewTag() {
  clearTimeout(tagTimer);
  tagTimer = setTimeout(showTagPreview, 250);
}
async function showTagPreview() {
  const text = $("tag").value;
  const img = $("tag-preview"), info = $("tag-info");
  const n = ++tagRequest;
  if (!text) { img.hidden = true; info.hidden = true; info.classList.remove("error"); return; }
  const q = new URLSearchParams({ text });
  const form = new FormData($("job-form"));
  for (const k of ["shape", "size_mm", "preset", "printer", "extent_mm", "lamp_diameter_mm",
                   "light_height_mm", "render_res", "ior"]) {
    const v = form.get(k);
    if (v) q.set(k, v);
  }
  const pic = $("image-preview");
  if ($("image").files[0] && pic.naturalWidth) q.set("picture_aspect", String(pic.naturalWidth / pic.naturalHeight));
  let r;
  try { r = await fetch(`/api/tag-preview?${q}`); } catch (e) { return; }
  if (n !== tagRequest) return;  // a newer text is on its way
  if (r.ok) {
    const blob = await r.blob();
    img.src = URL.createObjectURL(blob); img.hidden = false;
    info.classList.remove("error");
    info.textContent = `QR code version ${r.headers.get("X-Tag-Version")}, error correction ` +
      `${r.headers.get("X-Tag-Error-Correction")}, modules ${Number(r.headers.get("X-Tag-Module-Mm")).toFixed(2)} mm ` +
      `on a ${Number(r.headers.get("X-Tag-Side-Mm")).toFixed(0)} mm square of the plate.`;
  } else {
    let body = null;
    try { body = await r.json(); } catch (e) { /* not JSON */ }
    img.hidden = true;
    info.classList.add("error");
    info.textContent = describeError(body, r.status);
  }
  info.hidden = false;
}
$("tag").addEventListener("input", previewTag);
$("job-form").addEventListener("change", (ev) => { if (ev.target.id !== "tag" && $("tag").value) previewTag(); });

$("job-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  showError($("form-error"), "");
  if (!$("image").files[0] && !$("tag").value) { showError($("form-error"), "Choose a picture, write a tag's text, or both."); return; }
  const data = new FormData($("job-form"));
  for (const [k, v] of [...data.entries()]) if (v === "") data.delete(k);  // the preset decides
  if (!$("image").files[0]) data.delete("image");  // a tag alone: no empty file part
  $("submit").disabled = true;
  try {
    const job = await api("/api/jobs", { method: "POST", body: data, headers: authHeaders() });
    rememberJob(job.id, job.token);  // the only time the service tells it
    watch(job.id);
    refreshRecent();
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
  shown = new Map(); $("recipe").textContent = "…";
  location.hash = `job=${id}`;
  $("job").hidden = false; $("result").hidden = true;
  $("job-id").textContent = id.slice(0, 8);
  $("preview-img").hidden = true; $("tag-read-fig").hidden = true;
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
    info = await api(`/api/jobs/${id}`, { headers: authHeaders(id) });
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
    pollTimer = setTimeout(poll, LINK_REFRESH_MS);  // fresh signed links for the downloads
  }
}

function render(info) {
  const pct = Math.max(0, Math.min(100, info.percent || 0));
  $("bar").style.width = `${pct}%`;
  let text;
  if (info.status === "queued") {
    text = info.position > 0 ? `Waiting in the queue (${info.position} ahead)` : "Waiting for a worker…";
  } else if (info.status === "running") {
    text = `${STAGE_WORDS[info.stage] || info.stage || "starting"} · ${pct.toFixed(0)}%`;
    if (info.stage === "optimize" && info.iterations) text += ` · iteration ${info.iteration}/${info.iterations}`;
    if (info.stage === "optimize" && info.loss != null) text += ` · loss ${info.loss.toPrecision(3)}`;
    if (info.eta_s != null) text += ` · about ${fmtSeconds(info.eta_s)} left`;
    if (info.cancel_requested) text += " · cancelling…";
  } else if (info.status === "succeeded") {
    text = `Done${info.elapsed_s ? ` in ${fmtSeconds(info.elapsed_s)}` : ""}.`;
    const variant = info.figures && info.figures.engine && info.figures.engine.variant;
    if (variant) text += ` Mitsuba variant ${variant}.`;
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
  if (files["target.png"] && plain($("target-img").src) !== new URL(plain(files["target.png"]), location.href).href) {
    $("target-img").src = files["target.png"];
  }
  const key = `${info.iteration}-${info.stage}-${info.status}`;
  if ((files["preview.png"] || files["caustic.png"]) && key !== lastPreviewKey) {
    lastPreviewKey = key;
    const img = new Image();
    img.onload = () => { $("preview-img").src = img.src; $("preview-img").hidden = false; };
    img.src = `${info.links.preview}&t=${Date.now()}`;
    $("preview-caption").textContent = files["caustic.png"] ? "Final caustic (rendered from the jelly mesh)" : "Caustic preview";
  }
  if (info.loss != null && info.iteration != null &&
      (!lossPoints.length || lossPoints[lossPoints.length - 1][0] !== info.iteration)) {
    lossPoints.push([info.iteration, info.loss]);
    drawLoss();
  }
  showResult(info);
}

// What the status's stage means, in words.
const STAGE_WORDS = {
  start: "starting", init: "optimal-transport start", optimize: "optimising",
  export: "exporting the jelly, mold and print files", verify: "checking the caustic of jelly.stl",
  verify_printed: "checking the printed top", dessert: "rendering the dessert",
  tolerance: "checking the tolerance", done: "done",
};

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

// A figure (result.json's convention: the render blurred 1 px) and beside it what a perfect
// caustic of the picture scores (fidelity.ceiling).
function fmtCorr(block, ceiling) {
  if (!(block && block.correlation != null)) return "";
  const perfect = ceiling && ceiling.correlation != null ? ` (a perfect caustic: ${Number(ceiling.correlation).toFixed(2)})` : "";
  return ` · correlation ${Number(block.correlation).toFixed(2)}${perfect}`;
}

function showImage(imgId, url, figure) {
  const img = $(imgId);
  img.src = url;
  if (figure) figure.hidden = false;
}

// The files final so far: every file once the job has succeeded, else the status's list
// (the export's files while the checks run, and still when a later check fails).
function finalFiles(info) {
  const files = (info.links && info.links.files) || {};
  const names = info.status === "succeeded" ? Object.keys(files) : (info.final_files || []);
  const out = {};
  for (const n of names) if (files[n]) out[n] = files[n];
  return out;
}

// Shows what is final as it arrives: the downloads, the 3D view and the recipe once the
// export has ended, the pictures and figures as each check ends, result.json at the end.
async function showResult(info) {
  const id = info.id;
  const final = finalFiles(info);
  if (!final["mold.stl"]) return;
  // a file is new when its path is (a signed link's query changes as it is renewed)
  const fresh = (name) => final[name] && shown.get(name) !== plain(final[name]);
  const mark = (name) => shown.set(name, plain(final[name]));
  $("result").hidden = false;
  const busy = info.status === "running" || info.status === "queued";
  $("result-state").textContent = busy
    ? "The mold and its print files are ready to download; the checks of the design are still running."
    : info.status === "failed" ? "A check failed after these files were made; the files listed here are complete and good to use."
    : info.status === "cancelled" ? "Cancelled during the checks; the files listed here were complete before it."
    : "";
  $("result-state").hidden = !$("result-state").textContent;
  $("dl-mold").href = final["mold.stl"];
  $("dl-jelly").hidden = !final["jelly.stl"];
  if (final["jelly.stl"]) $("dl-jelly").href = final["jelly.stl"];
  if (fresh("loss.png")) {  // the engine's full curve replaces the one drawn from polling
    mark("loss.png");
    const c = $("loss-canvas"), img = new Image();
    img.onload = () => { const g = c.getContext("2d"); g.fillStyle = "#fff"; g.fillRect(0, 0, c.width, c.height);
      const s = Math.min(c.width / img.width, c.height / img.height);
      g.drawImage(img, (c.width - img.width * s) / 2, (c.height - img.height * s) / 2, img.width * s, img.height * s); };
    img.src = final["loss.png"];
  }
  if (fresh("recipe.md")) {
    mark("recipe.md");
    try { renderMarkdown(await (await fetch(final["recipe.md"])).text(), $("recipe")); } catch (e) { shown.delete("recipe.md"); }
  }
  if (fresh("mold.stl") && viewerShownFor !== id) {
    mark("mold.stl");
    viewerShownFor = id;
    showModels(final);
  }
  let result = null;
  if (final["result.json"]) {
    try { result = await (await fetch(final["result.json"])).json(); } catch (e) { /* older job */ }
  }
  if (id !== currentJob) return;
  showExtras(final, result || info.figures || {}, result ? result.files || {} : {});
}

// What the 3D view can show: what the route prints (the master and the pour box the
// silicone mold is cast in) first, and the direct-print mold.
const MODELS = [["master", "Master (print, then cast silicone)"], ["pour_box", "Pour box"],
                ["mold", "Direct-print mold"]];

function showModels(final) {
  const bar = $("viewer-switch");
  bar.replaceChildren();
  const have = MODELS.filter(([key]) => final[`${key}.stl`]);
  for (const [key, label] of have) {
    const b = document.createElement("button");
    b.type = "button"; b.className = "secondary"; b.textContent = label; b.dataset.model = key;
    b.addEventListener("click", () => pickModel(key, final[`${key}.stl`]));
    bar.appendChild(b);
  }
  bar.hidden = have.length < 2;
  if (have.length) pickModel(have[0][0], final[`${have[0][0]}.stl`]);
}

function pickModel(key, url) {
  for (const b of $("viewer-switch").querySelectorAll("button")) {
    b.setAttribute("aria-pressed", String(b.dataset.model === key));
  }
  $("viewer").dataset.model = key;
  const label = (MODELS.find(([k]) => k === key) || [key, key])[1];
  $("viewer").setAttribute("aria-label", `3D view: ${label}`);
  showMold(url);
}

// The lamp to use and how to hang it (result.json's lamp_guidance), and how the picture holds
// under lamps of other sizes (its tolerance's lamp_sizes).
function showLamp(figures) {
  const g = figures.lamp_guidance;
  const box = $("lamp");
  box.hidden = !(g && g.lines && g.lines.length);
  if (box.hidden) return;
  const ul = $("lamp-lines");
  ul.replaceChildren();
  for (const line of g.lines) {
    const li = document.createElement("li"); li.textContent = line; ul.appendChild(li);
  }
  const sizes = figures.tolerance && figures.tolerance.lamp_sizes;
  $("lamp-sizes").hidden = !(sizes && sizes.length);
  if (sizes && sizes.length) {
    const ceil = figures.tolerance.ceiling;
    const perfect = ceil && ceil.correlation != null ? ` (a perfect caustic: ${Number(ceil.correlation).toFixed(2)})` : "";
    $("lamp-sizes").textContent = "Lamp size and the picture (correlation with yours): " + sizes.map((r) =>
      `${r.diameter_mm ? `${r.diameter_mm} mm` : "a point"} ${Number(r.correlation).toFixed(2)}`).join(" · ") + perfect + ".";
  }
}

// The edible tag's code as read back from the design's own renders (result.json's tag block):
// the decoded text beside the caustic preview, or plainly that it did not read.
const READ_WORDS = { exported: "as exported", printed_finished: "printed and finished" };
function showTagRead(tag) {
  const fig = $("tag-read-fig");
  fig.hidden = !tag;
  if (!tag) return;
  fig.dataset.ok = String(Boolean(tag.ok));
  const lines = Object.entries(tag.reads || {}).map(([k, r]) =>
    `${READ_WORDS[k] || k}: ${r.text == null ? "nothing read" : `“${r.text}”`}${r.exact ? " ✓" : " ✗"}` +
    (r.faint_modules ? ` · ${r.faint_modules} faint modules` : ""));
  const redrawn = tag.redrawn ? `\ndrawn again with mask ${tag.mask}: mask ${tag.redrawn.mask} left ` +
    `${tag.redrawn.faint_modules} of ${tag.redrawn.modules} modules faint` : "";
  const faint = Object.keys(tag.faint || {}).length ?
    "\nWARNING: many modules are faint; a phone may miss them (see the tag summary)" : "";
  $("tag-read").textContent = `${tag.ok ? "Reads" : "Does NOT read back exactly"}: “${tag.text}”\n` +
    `QR version ${tag.version}, error correction ${tag.error_correction}, mask ${tag.mask}, modules ${tag.module_mm} mm\n\n` +
    lines.join("\n") + (tag.largest_lamp_read_mm != null ? `\nreads under lamps up to ${tag.largest_lamp_read_mm} mm` : "") +
    redrawn + faint;
}

// The figures as they arrive (from the status while the checks run, result.json at the end):
// the dessert, the printed caustics, the printer and its finish, the tolerance summary, the
// Mitsuba variant that ran, and the print files.
function showExtras(final, figures, named) {
  const setImg = (imgId, name) => {
    if (final[name] && shown.get(name) !== plain(final[name])) { shown.set(name, plain(final[name])); $(imgId).src = final[name]; }
  };
  $("dessert").hidden = !final["dessert.png"];
  setImg("dessert-img", "dessert.png");
  $("plate").hidden = !final["plate.png"];
  setImg("plate-img", "plate.png");
  const pl = figures.plate;
  if (pl && pl.in_picture != null) {
    $("plate-cap").textContent = `The whole plate under the jelly: ${Math.round(100 * pl.in_picture)} % ` +
      `of the light lands in the picture; the brightest light beside it is ` +
      `${Math.round(100 * pl.around_peak)} % of the picture's lit level`;
  }
  const pr = figures.print;
  $("print-info").hidden = !pr;
  if (pr) {
    const finish = pr.finish ? `, finish: ${pr.finish.kind} (levels ${pr.finish.sigma_mm} mm)` : "";
    $("print-info").textContent = `Printer ${pr.printer}: ${pr.layer_mm} mm layers along ${pr.layer_axis}` +
      ` from ${pr.layer_origin_mm} mm${finish}.`;
  }
  const printed = figures.printed;
  const haveRaw = final["caustic_raw.png"] || final["caustic_finished.png"];
  $("printed").hidden = !(final["caustic.png"] || haveRaw);
  if (!$("printed").hidden) {
    setImg("designed-img", "caustic.png");
    const ceil = figures.fidelity && figures.fidelity.ceiling;
    $("designed-cap").textContent = `As designed${fmtCorr(figures.fidelity, ceil)}`;
    $("raw-fig").hidden = $("finished-fig").hidden = !(printed || haveRaw);
    setImg("raw-img", "caustic_raw.png");
    $("raw-cap").textContent = `As printed (raw)${fmtCorr(printed && printed.raw, ceil)}`;
    setImg("finished-img", "caustic_finished.png");
    $("finished-cap").textContent = `As printed and finished${fmtCorr(printed && printed.finished, ceil)}`;
  }
  showLamp(figures);
  showTagRead(figures.tag);
  const tol = figures.tolerance;
  $("tolerance").hidden = !(tol && tol.summary);
  if (tol && tol.summary) $("tolerance").textContent = `Tolerance: ${tol.summary}`;
  const variant = figures.engine && figures.engine.variant;
  $("engine-info").hidden = !variant;
  if (variant) $("engine-info").textContent = `Rendered with Mitsuba 3, variant ${variant}` +
    (variant.startsWith("cuda") ? " (GPU)." : " (CPU).");
  const DEFAULT_NAMES = { master: "master.stl", pour_box: "pour_box.stl", printer_config: "prusaslicer.ini" };
  for (const key of ["master", "pour_box", "printer_config"]) {
    const a = $(`dl-${key}`);
    const name = named[key] || DEFAULT_NAMES[key];
    a.hidden = !final[name];
    if (!a.hidden) { a.href = final[name]; a.textContent = `Download ${name}`; }
  }
}

$("cancel").addEventListener("click", async () => {
  try { render(await api(`/api/jobs/${currentJob}/cancel`, { method: "POST", headers: authHeaders(currentJob) })); }
  catch (e) { showError($("job-error"), e.message); }
});

$("delete").addEventListener("click", async () => {
  const id = currentJob;
  try {
    const r = await fetch(`/api/jobs/${id}`, { method: "DELETE", headers: authHeaders(id) });
    if (!r.ok && r.status !== 404) throw new Error(`The server answered ${r.status}.`);
  } catch (e) { showError($("job-error"), e.message); return; }
  forgetJob(id);
  currentJob = null; clearTimeout(pollTimer);
  $("job").hidden = true; $("result").hidden = true;
  location.hash = "";
  refreshRecent();
});

// ---- the 3D view of the models ------------------------------------------------------
let viewer = null;  // {THREE, renderer, scene, camera, controls, mesh}
let viewerLoad = 0;

async function makeViewer(box) {
  let THREE, STLLoader, OrbitControls;
  try {
    THREE = await import("three");
    ({ STLLoader } = await import("three/addons/STLLoader.js"));
    ({ OrbitControls } = await import("three/addons/OrbitControls.js"));
  } catch (e) { box.textContent = "The 3D viewer could not be loaded."; return null; }
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (e) { box.textContent = "This browser has no WebGL: download the STL to view it."; return null; }
  const w = box.clientWidth || 600, h = box.clientHeight || 380;
  renderer.setSize(w, h);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf4efe9);
  const camera = new THREE.PerspectiveCamera(40, w / h, 0.1, 5000);
  camera.up.set(0, 0, 1);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x806040, 1.2));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5); sun.position.set(1, -1, 2); scene.add(sun);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.enableDamping = true;
  const v = { THREE, STLLoader, renderer, scene, camera, controls, mesh: null };
  (function loop() { controls.update(); renderer.render(scene, camera); requestAnimationFrame(loop); })();
  return v;
}

async function showMold(url) {
  const box = $("viewer");
  const load = ++viewerLoad;
  box.dataset.loaded = "";
  if (!viewer) {
    box.textContent = "Loading the 3D view…";
    viewer = await makeViewer(box);
    if (!viewer) return;
  }
  const { THREE, STLLoader, renderer, scene, camera } = viewer;
  const geometry = await new Promise((ok, fail) => new STLLoader().load(url, ok, undefined, fail))
    .catch(() => null);
  if (load !== viewerLoad) return;  // another model was picked meanwhile
  if (!geometry) { box.textContent = "The model could not be loaded."; viewer = null; return; }
  geometry.computeVertexNormals(); geometry.computeBoundingBox(); geometry.center();
  if (viewer.mesh) { scene.remove(viewer.mesh); viewer.mesh.geometry.dispose(); }
  viewer.mesh = new THREE.Mesh(geometry, new THREE.MeshStandardMaterial({ color: 0xd9c7b0, roughness: 0.6 }));
  scene.add(viewer.mesh);
  const size = geometry.boundingBox.getSize(new THREE.Vector3()).length();
  camera.position.set(size * 0.9, -size * 1.1, size * 0.9);
  viewer.controls.target.set(0, 0, 0);
  if (renderer.domElement.parentNode !== box) { box.textContent = ""; box.appendChild(renderer.domElement); }
  box.dataset.loaded = "1";
}

// ---- this browser's jobs -----------------------------------------------------------------
async function refreshRecent() {
  const ul = $("recent-list");
  const mine = myJobs().slice(0, 15);
  const rows = await Promise.all(mine.map(async (j) => {
    try {
      const r = await fetch(`/api/jobs/${j.id}`, { headers: authHeaders(j.id) });
      if (r.status === 404) { forgetJob(j.id); return null; }  // expired or deleted
      return r.ok ? await r.json() : { id: j.id, status: "unknown" };
    } catch (e) { return { id: j.id, status: "unknown" }; }
  }));
  ul.innerHTML = "";
  const jobs = rows.filter(Boolean);
  if (!jobs.length) { const li = document.createElement("li"); li.textContent = "None yet."; ul.appendChild(li); return; }
  for (const j of jobs) {
    const li = document.createElement("li");
    const a = document.createElement("a");
    a.href = `#job=${j.id}`; a.textContent = j.id.slice(0, 8);
    a.addEventListener("click", (ev) => { ev.preventDefault(); watch(j.id); });
    const when = j.created_at ? new Date(j.created_at * 1000).toLocaleString() : "";
    li.append(a, ` · ${j.params ? j.params.shape.replace("_", " ") : ""} · ${j.status} · ${when}`);
    ul.appendChild(li);
  }
}

loadOptions();
refreshRecent();
function watchFromHash() {
  const m = location.hash.match(/job=([0-9a-f-]{36})/);
  if (m && m[1] !== currentJob) watch(m[1]);
}
window.addEventListener("hashchange", watchFromHash);
watchFromHash();
