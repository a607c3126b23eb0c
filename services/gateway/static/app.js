// The job service's page. Every request goes through the public API (/v1/...) a script would use, with the API key
// (when one is saved) as Authorization: Bearer; artifacts come from their presigned URLs (no key: storage checks
// the URL's own signature). Views: #/submit, #/jobs, #/jobs/ID (progress, then result), #/jobs/ID/3d.
"use strict";

const $ = (sel) => document.querySelector(sel);
const STAGES = ["flow", "memory", "masking", "inpainting", "reconstruction"];  // the order of services/jobs.py
const TERMINAL = ["succeeded", "failed", "cancelled"];

// -- the API ---------------------------------------------------------------------------------------------------
function apiKey() { return localStorage.getItem("hoi.apiKey") || ""; }
function authHeaders() { const k = apiKey(); return k ? { Authorization: `Bearer ${k}` } : {}; }

class ApiError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

// the gateway's message, verbatim: FastAPI puts it in {"detail": "..."} (a list for its own validation errors)
function detailOf(status, text) {
  try {
    const d = JSON.parse(text).detail;
    if (typeof d === "string") return d;
    if (d !== undefined) return JSON.stringify(d);
  } catch (e) { /* not JSON */ }
  return text || `HTTP ${status}`;
}

async function api(path, options = {}) {
  const r = await fetch(path, { ...options, headers: { ...authHeaders(), ...(options.headers || {}) } });
  if (!r.ok) {
    const err = new ApiError(r.status, detailOf(r.status, await r.text()));
    if (r.status === 401 || r.status === 403) notice(`${err.message} — enter an API key at the top right.`);
    throw err;
  }
  return r;
}
const apiJson = async (path, options) => (await api(path, options)).json();
const keyRefused = (e) => e instanceof ApiError && (e.status === 401 || e.status === 403);  // api() said so

// GET /v1/jobs/{id}/events: server-sent events read with fetch (EventSource can't send the Authorization header);
// onJob gets each event's job JSON; resolves when the stream ends (the job ended) or is aborted.
async function watchJob(id, onJob, signal) {
  const r = await api(`/v1/jobs/${id}/events`, { signal, headers: { Accept: "text/event-stream" } });
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = "";
  for (;;) {
    const { done, value } = await reader.read();
    if (done) return;
    buf += value.replace(/\r\n?/g, "\n");
    let end;
    while ((end = buf.indexOf("\n\n")) >= 0) {
      const block = buf.slice(0, end);
      buf = buf.slice(end + 2);
      const data = block.split("\n").filter((l) => l.startsWith("data:")).map((l) => l.slice(5).replace(/^ /, ""));
      if (data.length) onJob(JSON.parse(data.join("\n")));
    }
  }
}

// -- small helpers ---------------------------------------------------------------------------------------------
const plural = (n, one, many = `${one}s`) => `${n} ${n === 1 ? one : many}`;

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v; else if (k.startsWith("on")) e.addEventListener(k.slice(2), v); else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}
function setBar(bar, fraction, text) {
  bar.hidden = false;
  bar.querySelector("div").style.width = `${Math.round(100 * Math.max(0, Math.min(1, fraction)))}%`;
  bar.querySelector("span").textContent = text;
}
function bar(fraction, text) {
  const b = el("div", { class: "bar" }, el("div"), el("span"));
  setBar(b, fraction, text);
  return b;
}
function notice(text) { const n = $("#notice"); n.textContent = text; n.hidden = !text; }
function fmtSeconds(s) {
  if (!isFinite(s)) return "";
  if (s < 60) return `${Math.round(s)} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
  return `${Math.floor(s / 3600)} h ${Math.round((s % 3600) / 60)} min`;
}
function fmtTime(t) { return t ? new Date(t * 1000).toLocaleString() : ""; }

// -- routing ---------------------------------------------------------------------------------------------------
let leaveView = () => {};
function route() {
  leaveView();
  leaveView = () => {};
  notice("");
  for (const v of ["submit", "jobs", "job"]) $(`#view-${v}`).hidden = true;
  const h = location.hash || "#/jobs";
  let m;
  $("#nav-submit").classList.toggle("active", h === "#/submit");
  $("#nav-jobs").classList.toggle("active", h.startsWith("#/jobs"));
  if (h === "#/submit") showSubmit();
  else if ((m = h.match(/^#\/jobs\/([^/]+)(\/3d)?$/))) showJob(m[1], m[2] ? "3d" : "result");
  else showJobs();
}
window.addEventListener("hashchange", route);

// -- Submit ----------------------------------------------------------------------------------------------------
const picked = { archive: null, video: null, masks: null };

function showSubmit() { $("#view-submit").hidden = false; }

function mode() { return document.querySelector("input[name=mode]:checked").value; }

function describePicked() {
  $("#archive-chosen").textContent = picked.archive ? `${picked.archive.name} (${fmtBytes(picked.archive.size)})` : "";
  $("#video-chosen").textContent = [picked.video && `video: ${picked.video.name}`, picked.masks && `masks: ${picked.masks.name}`]
    .filter(Boolean).join(" · ");
}

function setupSubmit() {
  for (const r of document.querySelectorAll("input[name=mode]")) {
    r.addEventListener("change", () => {
      $("#mode-archive").hidden = mode() !== "archive";
      $("#mode-video").hidden = mode() !== "video";
    });
  }
  for (const name of ["archive", "video", "masks"]) {
    $(`#${name}`).addEventListener("change", (e) => { picked[name] = e.target.files[0] || null; describePicked(); });
  }
  for (const [zone, assign] of [["#drop-archive", (files) => { picked.archive = files[0]; }],
    ["#drop-video", (files) => {
      for (const f of files) {
        if (/^video\//.test(f.type) || /\.(mp4|avi|mov|mkv|webm)$/i.test(f.name)) picked.video = f; else picked.masks = f;
      }
    }]]) {
    const z = $(zone);
    z.addEventListener("dragover", (e) => { e.preventDefault(); z.classList.add("over"); });
    z.addEventListener("dragleave", () => z.classList.remove("over"));
    z.addEventListener("drop", (e) => {
      e.preventDefault();
      z.classList.remove("over");
      if (e.dataTransfer.files.length) { assign([...e.dataTransfer.files]); describePicked(); }
    });
  }
  $("#submit-form").addEventListener("submit", (e) => { e.preventDefault(); submit(); });
}

function submitForm() {
  const form = new FormData();
  if (mode() === "archive") {
    if (picked.archive) form.append("archive", picked.archive, picked.archive.name);
  } else {
    if (picked.video) form.append("video", picked.video, picked.video.name);
    if (picked.masks) form.append("masks", picked.masks, picked.masks.name);
    form.append("prompt", $("#prompt").value);
  }
  // config: the JSON field, with the window field on top; sent as typed: the gateway says what is wrong with it
  let config = $("#config").value.trim();
  const w = $("#window").value.trim();
  if (w) {
    let obj;
    try { obj = config ? JSON.parse(config) : {}; } catch (e) { obj = undefined; }
    // merged into an object only: anything else (text that is not JSON, null, a list) goes as typed, for the
    // gateway to refuse, rather than be dropped or turned into {"0": ...}
    if (obj !== null && typeof obj === "object" && !Array.isArray(obj)) config = JSON.stringify({ ...obj, window: Number(w) });
  }
  if (config) form.append("config", config);
  if ($("#chunk-size").value.trim()) form.append("chunk_size", $("#chunk-size").value.trim());
  const recon = $("#recon").value;
  if (recon === "off") form.append("reconstruction", "false");
  else if (recon === "on") form.append("reconstruction", $("#recon-fields").value.trim() || "{}");
  return form;
}

function submit() {
  const err = $("#submit-error"), button = $("#submit-button"), progress = $("#upload-bar");
  err.hidden = true;
  const form = submitForm();
  // XMLHttpRequest, not fetch: only it reports the upload's progress
  const xhr = new XMLHttpRequest();
  xhr.open("POST", "/v1/jobs");
  for (const [k, v] of Object.entries(authHeaders())) xhr.setRequestHeader(k, v);
  xhr.upload.onprogress = (e) => {
    if (e.lengthComputable) setBar(progress, e.loaded / e.total, `uploading ${fmtBytes(e.loaded)} of ${fmtBytes(e.total)}`);
  };
  xhr.upload.onload = () => setBar(progress, 1, "uploaded; the gateway is validating and storing the input…");
  xhr.onload = () => {
    button.disabled = false;
    if (xhr.status === 202) {
      const job = JSON.parse(xhr.responseText);
      progress.hidden = true;
      location.hash = `#/jobs/${job.id}`;
    } else {
      progress.hidden = true;
      err.textContent = detailOf(xhr.status, xhr.responseText);
      err.dataset.status = xhr.status;
      err.hidden = false;
    }
  };
  xhr.onerror = () => {
    button.disabled = false;
    progress.hidden = true;
    err.textContent = "the upload failed: no answer from the gateway";
    err.hidden = false;
  };
  button.disabled = true;
  setBar(progress, 0, "uploading…");
  xhr.send(form);
}

// -- Jobs ------------------------------------------------------------------------------------------------------
function overall(job) {
  // share of the work done: the stages weigh the same
  if (job.state === "succeeded") return 1;
  const p = job.progress || {};
  let f = 0;
  for (const s of STAGES) if (p[s]) f += p[s].chunks ? p[s].chunks_done / p[s].chunks : 0;
  return f / STAGES.length;
}

function showJobs() {
  $("#view-jobs").hidden = false;
  let timer = null, stopped = false;
  const refresh = async () => {
    try {
      const list = await apiJson("/v1/jobs?limit=50");
      const body = $("#jobs-table tbody");
      body.replaceChildren(...list.jobs.map((j) => el("tr", { "data-id": j.id, onclick: () => { location.hash = `#/jobs/${j.id}`; } },
        el("td", {}, el("code", {}, j.id.slice(0, 10))), el("td", {}, j.name || ""),
        el("td", {}, el("span", { class: `state ${j.state}` }, j.state)), el("td", {}, TERMINAL.includes(j.state) ? "" : j.stage),
        el("td", {}, j.frames ?? ""), el("td", {}, bar(overall(j), `${Math.round(100 * overall(j))}%`)),
        el("td", {}, fmtTime(j.created)))));
      $("#jobs-more").textContent = list.total > list.jobs.length ? `${list.jobs.length} newest of ${list.total}` : "";
    } catch (e) {
      if (!(e instanceof ApiError)) notice(`jobs: ${e.message}`);
    }
    if (!stopped) timer = setTimeout(refresh, 2000); // the list polls; one job's page streams its events
  };
  refresh();
  leaveView = () => { stopped = true; clearTimeout(timer); };
}

// -- One job -----------------------------------------------------------------------------------------------------
let current = null; // {id, job, abort, result?: {...}, viewer?}
let viewer = null; // the page's one SplatViewer

function showJob(id, tab) {
  $("#view-job").hidden = false;
  if (!current || current.id !== id) {
    if (current) {
      current.abort.abort();
      if (current.stopPlayer) current.stopPlayer();
    }
    current = { id, job: null, abort: new AbortController(), events: 0 };
    // nothing of the job shown before stays: its downloads, figures, frames and targets
    for (const s of ["#downloads tbody", "#figures tbody", "#target"]) $(s).replaceChildren();
    for (const s of ["#frame-label", "#frames-loaded", "#splat-info"]) $(s).textContent = "";
    $("#job-id").textContent = id;
    $("#job-name").textContent = "";
    $("#job-state").textContent = "";
    $("#stages").replaceChildren();
    $("#job-error").hidden = true;
    $("#job-tabs").hidden = true;
    $("#result").hidden = true;
    $("#view3d").hidden = true;
    follow(current);
  }
  current.tab = tab;
  // back on a job whose listing timer was held while away: read again when due (at once if stale by now)
  if (current.staleAt) relistIn(current, Math.max(0, current.staleAt - Date.now()));
  showTab();
  const shown = current;
  leaveView = () => {
    if (shown.stopPlayer) shown.stopPlayer();  // no frames advancing on a view that is gone
    clearTimeout(shown.relist);  // nor its URLs signed again while the jobs list is on screen
  };
}

async function follow(c) {
  $("#job-live").textContent = "connecting to the job's events…";
  try {
    await watchJob(c.id, (job) => { c.events++; renderJob(c, job); }, c.abort.signal);
    if (c.job && TERMINAL.includes(c.job.state)) {
      $("#job-live").textContent = `${c.job.state} · the events stream ended after ${c.events} event${c.events === 1 ? "" : "s"}`;
    } else {
      $("#job-live").textContent = "the events stream ended early; reload to reconnect";
    }
  } catch (e) {
    if (e.name === "AbortError") return;
    $("#job-live").textContent = "";
    notice(`job ${c.id}: ${e.message}`);
  }
}

function eta(p, frames, job) {
  // from the chunks' own clock: frames done since the stage's first chunk started, against the job's last update
  const started = p.per_chunk.map((c) => c.started).filter(Boolean);
  if (!p.frames_done || !started.length || p.chunks_done === p.chunks) return "";
  const elapsed = (job.updated || Date.now() / 1000) - Math.min(...started);
  if (elapsed <= 0) return "";
  return `· ETA ${fmtSeconds((elapsed * (frames - p.frames_done)) / p.frames_done)}`;
}

function renderJob(c, job) {
  c.job = job;
  $("#job-name").textContent = job.name || "";
  const st = $("#job-state");
  st.textContent = job.state;
  st.className = `state ${job.state}`;
  st.dataset.state = job.state;
  // (an ended job's line is follow()'s, once its stream ends: a late answer to Cancel must not wipe it)
  if (!TERMINAL.includes(job.state)) $("#job-live").textContent = `live · ${c.events} update${c.events === 1 ? "" : "s"} received`;
  const frames = job.frames || 0;
  $("#stages").replaceChildren(...STAGES.map((s) => {
    const p = (job.progress || {})[s];
    if (!p) return el("div");
    const failed = p.per_chunk.some((x) => x.state === "failed");
    const running = TERMINAL.includes(job.state) ? 0  // a chunk of an ended job may still say running
      : p.per_chunk.filter((x) => x.state === "running" || x.state === "retrying").length;
    // flow makes the pairs k -> k+1: one fewer than the frames
    const total = s === "flow" ? Math.max(frames - 1, 0) : frames, unit = s === "flow" ? "frame pairs" : "frames";
    const text = s === "reconstruction" && p.chunks_done === 0 && running ? "gathering, preview video, 3D training…"
      : `${p.frames_done} / ${total} ${unit} · chunks ${p.chunks_done}/${p.chunks}`;
    return el("div", { class: "stage", "data-stage": s }, el("b", {}, s), bar(total ? p.frames_done / total : 0, text),
      el("span", { class: "muted" }, failed ? "failed" : running ? `${running} chunk${running > 1 ? "s" : ""} running ${eta(p, total, job)}` : ""));
  }));
  const err = $("#job-error");
  if (job.error) {
    err.textContent = `failed in stage ${job.error.stage}, chunk ${job.error.chunk}: ${job.error.message}`;
    err.hidden = false;
  } else err.hidden = true;
  const cancel = $("#cancel");
  cancel.hidden = TERMINAL.includes(job.state);
  cancel.onclick = async () => {
    cancel.disabled = true;
    try { renderJob(c, await apiJson(`/v1/jobs/${c.id}`, { method: "DELETE" })); } catch (e) { notice(e.message); }
    cancel.disabled = false;
  };
  if (job.state === "succeeded" && !c.result) {
    c.result = loadResult(c).catch((e) => notice(`job ${c.id}: the result could not be loaded: ${e.message}`));
    $("#job-tabs").hidden = false;
    showTab();
  }
}

function showTab() {
  const c = current;
  const tabs = $("#job-tabs");
  $("#tab-result").classList.toggle("active", c.tab === "result");
  $("#tab-3d").classList.toggle("active", c.tab === "3d");
  $("#tab-result").href = `#/jobs/${c.id}`;
  $("#tab-3d").href = `#/jobs/${c.id}/3d`;
  if (tabs.hidden) return;
  $("#result").hidden = c.tab !== "result";
  $("#view3d").hidden = c.tab !== "3d";
  if (c.tab === "3d") show3d(c);
}

// -- Result: artifacts, figures, the side-by-side player -----------------------------------------------------------
// Each await may return after another job was opened: then this one's result goes nowhere (`c !== current`).
// Presigned URLs expire (the gateway's presign_seconds, an hour by default), so the listing is read again when 80% of
// their lifetime has gone: a page left open still downloads, switches targets and opens the 3D tab. The lifetime is
// measured on the gateway's clock (its Date header against expires_at): the browser's clock may be off.
async function listArtifacts(c) {
  const r = await api(`/v1/jobs/${c.id}/artifacts`);
  const arts = await r.json();
  if (c !== current) return;
  c.artifacts = Object.fromEntries(arts.artifacts.map((a) => [a.name, a]));
  $("#downloads tbody").replaceChildren(...arts.artifacts.filter((a) => !/\/\d+\.png$/.test(a.name)).map((a) =>
    // a presigned URL is another origin, where `download` is ignored: it opens beside the page, not over it
    el("tr", {}, el("td", {}, el("a", { href: a.url, download: a.name.split("/").pop(),
      ...(a.url.startsWith("/") ? {} : { target: "_blank", rel: "noopener" }) }, a.name)),
      el("td", {}, fmtBytes(a.size)), el("td", {}, el("code", {}, a.sha256.slice(0, 16))))));
  const expiries = arts.artifacts.filter((a) => a.expires_at).map((a) => Date.parse(a.expires_at));  // none: hoi view
  if (!expiries.length) return;
  const served = Date.parse(r.headers.get("date") || "");
  let life = Math.min(...expiries) - served;
  if (!(life > 0)) life = Math.min(...expiries) - Date.now();  // no Date header, or a proxy's clock far off
  if (!(life > 0)) return;
  // setTimeout fires at once past 2^31 ms (24.8 days): a longer presign_seconds is read again within that
  relistIn(c, Math.min(Math.max(1000, 0.8 * life), 2 ** 31 - 1));
}

function relistIn(c, wait) {
  c.staleAt = Date.now() + wait;
  clearTimeout(c.relist);
  c.relist = setTimeout(() => listArtifacts(c).catch((e) => {
    artifactsFailed(c, e);
    if (c === current) relistIn(c, 30000);  // a gateway restarting, a proxy's 502: tried again, not left to expire
  }), wait);
}

function artifactsFailed(c, e) {
  // not over another job's page, nor over api()'s own notice of a missing or refused key
  if (c === current && !keyRefused(e)) {
    notice(`job ${c.id}: the artifact list: ${e.message}`);
  }
}

// before a presigned URL is used: a timer may have fired late (a sleeping laptop, a background tab)
async function freshArtifacts(c) {
  if (c.staleAt && Date.now() >= c.staleAt) await listArtifacts(c);
}

async function loadResult(c) {
  c.abort.signal.addEventListener("abort", () => clearTimeout(c.relist));
  await listArtifacts(c);
  if (c !== current) return {};
  const byName = c.artifacts;
  let manifest = {};
  if (byName["manifest.json"]) {
    const r = await fetch(byName["manifest.json"].url);
    if (r.ok) manifest = await r.json(); else notice(`manifest.json: HTTP ${r.status} from storage`);
    if (c !== current) return {};
  }
  // several targets (the object and the person): one at a time, picked here; their outputs are under their names
  const targets = (manifest.targets || c.job.targets || []).map((t) => t.name);
  const pick = $("#target");
  pick.replaceChildren(...targets.map((n) => el("option", { value: n }, n)));
  $("#target-pick").hidden = targets.length === 0;
  const show = async (target) => {
    c.target = target;
    await freshArtifacts(c);
    if (c !== current || c.target !== target) return;  // another job, or another target picked meanwhile
    const byName = c.artifacts;
    const out = outputs(target);
    c.splatName = [out.splat, out.avatar].find((n) => byName[n]);
    $("#tab-3d").hidden = !c.splatName;
    let recon = null;
    if (byName[out.recon]) {
      const r = await fetch(byName[out.recon].url);
      if (r.ok) recon = await r.json();
      if (c !== current) return;
    }
    const entry = (manifest.targets || []).find((t) => t.name === target);
    figures(c.job, entry ? { ...manifest, self_consistency: entry.self_consistency, prompt: entry.prompt } : manifest, recon);
    if (c.stopPlayer) c.stopPlayer();
    const sources = await frameSources(c.id, byName, c.job.frames || manifest.frames || 0, out);
    if (c === current && c.target === target) player(c, sources);
  };
  pick.onchange = () => show(pick.value).catch((e) => notice(`target ${pick.value}: ${e.message}`));
  await show(targets[0] || null);
  return { manifest };
}

function outputs(target) {
  // where a target's outputs are: hoi run's layout, per target under its name when there are several
  if (!target) return { tars: ["completed.tar", "masks.tar"], completed: "completed", masks: "masks",
    splat: "object.splat", avatar: "avatar.splat", recon: "reconstruction.json" };
  return { tars: [`completed/${target}.tar`, `masks/${target}.tar`], completed: `completed/${target}`,
    masks: `masks/${target}`, splat: `splat/${target}/object.splat`, avatar: `splat/${target}/avatar.splat`,
    recon: `splat/${target}/reconstruction.json` };
}

function figures(job, m, recon) {
  const rows = [["frames", m.frames ?? job.frames], ["size", m.height ? `${m.width} × ${m.height}` : (m.size ? `${m.size[1]} × ${m.size[0]}` : "")],
    ["prompt", m.prompt ?? ""], ["chunks", m.n_chunks ? `${m.n_chunks} of ${plural(m.chunk_size, "frame")}` : ""]];
  const sc = m.self_consistency;
  rows.push(["self-consistency (warp error ×10³, lower is steadier)",
    sc && sc.warp_err != null ? `${sc.warp_err.toFixed(2)} over ${sc.pairs} consecutive pairs (${sc.flow} flow between the completed frames, no ground truth)`
      : sc ? "no consecutive pairs to compare (one frame)" : "not in this manifest"]);
  if (m.wall_seconds) rows.push(["wall time", `${m.wall_seconds.toFixed(1)} s`]);
  const secs = m.stage_seconds || {};
  for (const [k, v] of Object.entries(secs)) rows.push([`seconds: ${k}`, Number(v).toFixed(2)]);
  if (recon) {
    rows.push(["splat", `${recon.gaussians} Gaussians, ${recon.iterations} iterations, ${recon.rasterizer} rasterizer`]);
    if (recon.held_out && recon.held_out.frames && recon.held_out.psnr_m != null) rows.push(["splat held-out PSNR-M", `${recon.held_out.psnr_m.toFixed(2)} dB on ${plural(recon.held_out.frames, "frame")}`]);
  }
  $("#figures tbody").replaceChildren(...rows.filter((r) => r[1] !== "" && r[1] !== undefined)
    .map(([k, v]) => el("tr", { "data-figure": k.split(" ")[0] }, el("th", {}, k), el("td", {}, v))));
}

// A tar (ustar) archive's files, as Blobs by name.
function untar(buffer) {
  const u8 = new Uint8Array(buffer), out = {};
  const str = (a, b) => new TextDecoder().decode(u8.subarray(a, b)).replace(/\0.*$/s, "");
  for (let at = 0; at + 512 <= u8.length;) {
    if (u8[at] === 0) break;
    const name = (str(at + 345, at + 500) ? str(at + 345, at + 500) + "/" : "") + str(at, at + 100);
    const size = parseInt(str(at + 124, at + 136).trim() || "0", 8);
    const type = String.fromCharCode(u8[at + 156] || 48);
    if (type === "0" || type === "\0") out[name] = new Blob([u8.subarray(at + 512, at + 512 + size)], { type: "image/png" });
    at += 512 + Math.ceil(size / 512) * 512;
  }
  return out;
}

async function frameSources(id, byName, T, out) {
  // the outputs' frames: inside completed.tar and masks.tar (the service), or as files (`hoi view`)
  const blobs = {};
  for (const tar of out.tars) {
    if (!byName[tar]) continue;
    $("#frames-loaded").textContent = `fetching ${tar} (${fmtBytes(byName[tar].size)})…`;
    const r = await fetch(byName[tar].url);
    if (!r.ok) throw new Error(`${tar}: HTTP ${r.status} from storage`);
    Object.assign(blobs, untar(await r.arrayBuffer()));
  }
  const name = (t) => String(t).padStart(5, "0") + ".png";
  const src = (key) => (blobs[key] ? URL.createObjectURL(blobs[key]) : byName[key] ? byName[key].url : null);
  const frames = [];
  for (let t = 0; t < T; t++) {
    frames.push({ completed: src(`${out.completed}/${name(t)}`), amodal: src(`${out.masks}/amodal/${name(t)}`),
      occlusion: src(`${out.masks}/occlusion/${name(t)}`), input: `/v1/jobs/${id}/input/frames/${t}` });
  }
  return frames;
}

function loadImage(url, withKey) {
  // input frames come from the API (with the key), outputs from storage or blobs
  return (async () => {
    let src = url;
    if (withKey) {
      const r = await api(url);
      src = URL.createObjectURL(await r.blob());
    }
    const img = new Image();
    img.src = src;
    await img.decode();
    return img;
  })();
}

function player(c, frames) {
  const T = frames.length;
  const cache = new Map(); // "t:kind" -> Promise<Image|null>
  let inputSaid = false;
  const get = (t, kind) => {
    const key = `${t}:${kind}`;
    if (!cache.has(key)) {
      const url = frames[t][kind];
      cache.set(key, url ? loadImage(url, kind === "input").catch((e) => {
        // said once, where the canvas only says "input not available" (`hoi view` of a fetched job: start it with
        // --input); api() has already said what a missing key is
        if (kind === "input" && !inputSaid && c === current && !keyRefused(e)) {
          inputSaid = true;
          notice(`input frames: ${e.message}`);
        }
        return null;
      }) : Promise.resolve(null));
    }
    return cache.get(key);
  };
  const fps = (c.result_fps = 12);
  const scrub = $("#scrub"), label = $("#frame-label"), playBtn = $("#play");
  scrub.max = Math.max(0, T - 1);
  scrub.value = 0;
  let t = 0, playing = false, timer = null, shown = -1;
  const inputCanvas = $("#frame-input"), outCanvas = $("#frame-completed");

  async function draw(k) {
    const kinds = ["input", "completed"];
    const overlay = $("#overlay").value;
    if (overlay) kinds.push(overlay);
    const [inp, out, mask] = await Promise.all(kinds.map((kind) => get(k, kind)));
    if (k !== t) return; // a later frame was asked for meanwhile: both sides show the same frame, always
    const ref = out || inp;
    if (!ref) return;
    for (const cv of [inputCanvas, outCanvas]) { cv.width = ref.naturalWidth; cv.height = ref.naturalHeight; }
    const ci = inputCanvas.getContext("2d"), co = outCanvas.getContext("2d");
    if (inp) ci.drawImage(inp, 0, 0, ref.naturalWidth, ref.naturalHeight);
    else { ci.fillStyle = "#ccc"; ci.fillRect(0, 0, ref.naturalWidth, ref.naturalHeight); ci.fillStyle = "#555"; ci.fillText("input not available", 8, 16); }
    checkerboard(co, ref.naturalWidth, ref.naturalHeight);
    if (out) co.drawImage(out, 0, 0);
    if (mask) for (const ctx of [ci, co]) tint(ctx, mask, overlay === "amodal" ? [37, 99, 201] : [230, 60, 30]);
    label.textContent = `frame ${k + 1} / ${T}`;
    shown = k;
    inputCanvas.dataset.frame = outCanvas.dataset.frame = k;
  }
  const go = (k) => { t = (k + T) % T; scrub.value = t; draw(t); for (let j = 1; j <= 6 && T; j++) { get((t + j) % T, "input"); get((t + j) % T, "completed"); } };
  scrub.oninput = () => go(Number(scrub.value));
  $("#overlay").onchange = () => go(t);
  playBtn.onclick = () => {
    playing = !playing;
    playBtn.textContent = playing ? "Pause" : "Play";
    clearInterval(timer);
    if (playing) timer = setInterval(() => { if (shown === t) go(t + 1); }, 1000 / fps);
  };
  c.abort.signal.addEventListener("abort", () => clearInterval(timer));
  c.stopPlayer = () => { clearInterval(timer); playing = false; playBtn.textContent = "Play"; };
  $("#frames-loaded").textContent = plural(T, "frame");
  if (T) go(0);
}

function checkerboard(ctx, w, h) {
  for (let y = 0; y < h; y += 8) for (let x = 0; x < w; x += 8) {
    ctx.fillStyle = ((x + y) / 8) % 2 ? "#c8c8c8" : "#f0f0f0";
    ctx.fillRect(x, y, 8, 8);
  }
}

function tint(ctx, mask, rgb) {
  // the mask (0/255 PNG) as a translucent colour over what is drawn
  const w = ctx.canvas.width, h = ctx.canvas.height;
  const tmp = document.createElement("canvas");
  tmp.width = w; tmp.height = h;
  const t = tmp.getContext("2d");
  t.drawImage(mask, 0, 0, w, h);
  const img = t.getImageData(0, 0, w, h);
  for (let i = 0; i < img.data.length; i += 4) {
    const on = img.data[i] > 127;
    img.data[i] = rgb[0]; img.data[i + 1] = rgb[1]; img.data[i + 2] = rgb[2]; img.data[i + 3] = on ? 110 : 0;
  }
  t.putImageData(img, 0, 0);
  ctx.drawImage(tmp, 0, 0);
}

// -- 3D ---------------------------------------------------------------------------------------------------------
async function show3d(c) {
  if (!c.result) return;
  await c.result;
  if (!c.artifacts) return; // the result failed to load (the notice says why)
  try {
    await freshArtifacts(c);
  } catch (e) {
    artifactsFailed(c, e);
    return;
  }
  if (c !== current) return;
  if (viewer && viewer.shown === `${c.id}/${c.splatName}`) return;
  if (!c.splatName) {
    $("#splat-info").textContent = "this job has no splat of this target (3D reconstruction needs camera.json)";
    return;
  }
  const canvas = $("#splat-canvas");
  if (!viewer) {  // one for the page, every job's splat in turn: each viewer draws its canvas until the page goes
    try {
      viewer = window.hoiViewer = new SplatViewer(canvas);
    } catch (e) {
      notice(e.message);
      return;
    }
  }
  c.viewer = viewer;
  viewer.shown = `${c.id}/${c.splatName}`;
  const turntable = $("#turntable");
  turntable.checked = true;
  turntable.onchange = () => c.viewer.setAutoplay(turntable.checked);
  c.viewer.onautoplay = (on) => { turntable.checked = on; };
  $("#fit").onclick = () => c.viewer.fit();
  c.viewer.onbudget = (drawn, n, scale) => {  // what the GPU keeps up with (a software renderer: little)
    $("#splat-info").textContent = `${n} splats` + (drawn < n ? `; drawing the ${drawn} most visible` : "")
      + (scale < 1 ? ` at ${Math.round(100 * scale)}% resolution` : "");
  };
  const a = c.artifacts[c.splatName];
  const b = $("#splat-bar");
  try {
    const n = await c.viewer.load(a.url, (f, text) => setBar(b, f, text), a.size);
    $("#splat-info").textContent = `${n} splats`;
    canvas.dataset.splats = n;
  } catch (e) {
    viewer.shown = null;  // tried again when the tab is opened again
    notice(`${c.splatName}: ${e.message}`);
  }
}

// -- start -------------------------------------------------------------------------------------------------------
$("#api-key").value = apiKey();
$("#key-form").addEventListener("submit", (e) => {
  e.preventDefault();
  const k = $("#api-key").value.trim();
  if (k) localStorage.setItem("hoi.apiKey", k); else localStorage.removeItem("hoi.apiKey");
  notice("");
  if (current) {  // the job on screen is read again with the new key (or refused without one)
    current.abort.abort();
    if (current.stopPlayer) current.stopPlayer();
    current = null;
  }
  route();
});
// back to a page left in the background or on a laptop that slept: its timers were held back, its links may have
// gone stale. A download link clicked once they have is signed again first (the click's activation lasts seconds).
function refreshIfStale() {
  const c = current;
  if (c && c.artifacts) freshArtifacts(c).catch((e) => artifactsFailed(c, e));
}
document.addEventListener("visibilitychange", () => { if (!document.hidden) refreshIfStale(); });
window.addEventListener("focus", refreshIfStale);
$("#downloads").addEventListener("click", async (e) => {
  const link = e.target.closest("a");
  const c = current;
  if (!link || !c || !c.staleAt || Date.now() < c.staleAt || link.getAttribute("href").startsWith("/")) return;
  e.preventDefault();
  try {
    await listArtifacts(c);
  } catch (err) {
    artifactsFailed(c, err);
    return;
  }
  const a = c.artifacts && c.artifacts[link.textContent];
  if (a && c === current) window.open(a.url, "_blank", "noopener");
});
setupSubmit();
route();
