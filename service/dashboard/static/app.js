// The geola dashboard: sign in with an API key (session storage), upload scans,
// follow jobs, view a mesh. Everything goes through the public API under /v1.
import { Viewer, parsePly, decimate } from './viewer.js';

const $ = (s, el = document) => el.querySelector(s);
const KEY = 'geola.apiKey';
const ACTIVE = new Set(['queued', 'running']);
const S = { config: null, selected: new Set(), timer: null, viewer: null, jobId: null, optionsOk: true };

function esc(v) {
  return String(v ?? '').replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));
}
const fmt = (x, d = 2) => (x === undefined || x === null || Number.isNaN(+x) ? '–' : (+x).toFixed(d));
function detail(body) {
  const d = body && body.detail;
  if (Array.isArray(d)) return d.map((e) => e.msg || JSON.stringify(e)).join('; ');
  return typeof d === 'string' ? d : JSON.stringify(body);
}

async function api(path, opts = {}) {
  const headers = { 'X-API-Key': sessionStorage.getItem(KEY) || '', ...(opts.headers || {}) };
  if (opts.json !== undefined) { headers['Content-Type'] = 'application/json'; opts.body = JSON.stringify(opts.json); }
  const r = await fetch(path, { ...opts, headers });
  if (r.status === 401) { signOut('your key was refused'); throw new Error('unauthorised'); }
  if (!r.ok) {
    let body = null; try { body = await r.json(); } catch (e) { /* not JSON */ }
    throw new Error(`${r.status}: ${body ? detail(body) : r.statusText}`);
  }
  return r;
}

// ---- sign in ---------------------------------------------------------------
function signOut(why) {
  sessionStorage.removeItem(KEY);
  clearInterval(S.timer);
  $('#app').hidden = true; $('#signout').hidden = true; $('#who').textContent = '';
  $('#signin').hidden = false; $('#signin-error').textContent = why || '';
}

async function signIn(key) {
  const r = await fetch('/v1/jobs?limit=1', { headers: { 'X-API-Key': key } });
  if (!r.ok) throw new Error(r.status === 401 ? 'this key is not valid' : `the API answered ${r.status}`);
  sessionStorage.setItem(KEY, key);
}

async function start() {
  $('#signin').hidden = true; $('#app').hidden = false; $('#signout').hidden = false;
  $('#who').textContent = `key ${sessionStorage.getItem(KEY).slice(0, 8)}…`;
  if (!S.config) S.config = await (await fetch('/v1/dashboard/config')).json();
  buildOptions();
  route();
}

// ---- upload form -------------------------------------------------------------
function buildOptions() {
  const c = S.config, o = c.options, form = $('#options');
  if (form.dataset.built) return;
  form.dataset.built = '1';
  const parts = [];
  if (o.mode) parts.push(`<label>Mode <select name="mode">${o.mode.enum.map((m) =>
    `<option${m === c.defaults.mode ? ' selected' : ''}>${esc(m)}</option>`).join('')}</select></label>`);
  // "auto" (the grid from the data) or an even number in the API's bounds: a text input
  // with suggestions, checked by the API's own rule as you type
  if (o.resolution) parts.push(`<label title="${esc(o.resolution.description)}">Resolution <input name="resolution"
    list="resolution-choices" size="6" value="${esc(String(c.defaults.resolution))}"><datalist id="resolution-choices">
    ${['auto', 128, 256, o.resolution.maximum].map((v) => `<option value="${esc(String(v))}">`).join('')}</datalist></label>`);
  parts.push(`<span>Formats ${o.formats.enum.map((f) => `<label><input type="checkbox" name="formats" value="${esc(f)}"
    ${c.defaults.formats.includes(f) ? 'checked' : ''}>${esc(f)}</label>`).join(' ')}</span>`);
  parts.push('<label>Name <input name="name" maxlength="200" placeholder="(file name)"></label>');
  parts.push(`<label title="${esc(o.tags.description)}">Tags <input name="tags" placeholder="a,b"></label>`);
  if (o.voxel) parts.push(`<label title="${esc(o.voxel.description)}">Voxel <input name="voxel" size="6" placeholder="off"></label>`);
  if (o.tile_meshes) parts.push('<label><input type="checkbox" name="tile_meshes">tile meshes</label>');
  parts.push('<label title="a ground-truth mesh: CD/F1/NC in the report">GT mesh <input type="file" name="gt_mesh"></label>');
  form.innerHTML = parts.join('');
  form.addEventListener('input', checkOptions);
  checkOptions();
}

function formOptions() {
  const f = $('#options'), out = {};
  for (const el of f.elements) {
    if (!el.name || el.type === 'file') continue;
    if (el.name === 'formats') continue;
    if (el.type === 'checkbox') out[el.name] = el.checked;
    else if (el.value.trim() !== '') out[el.name] = el.value.trim();
  }
  out.formats = [...f.querySelectorAll('input[name=formats]:checked')].map((e) => e.value).join(',');
  return out;
}

let checkSeq = 0;
async function checkOptions() {
  const seq = ++checkSeq;
  try {
    await api('/v1/dashboard/validate', { method: 'POST', json: formOptions() });
    if (seq === checkSeq) { S.optionsOk = true; $('#options-error').textContent = ''; }
  } catch (e) {
    if (seq === checkSeq) { S.optionsOk = false; $('#options-error').textContent = e.message; }
  }
}

function addFiles(files) {
  if (!S.optionsOk) { $('#options-error').textContent += ' (fix the options first)'; return; }
  for (const file of files) upload(file);
}

function uploadRow(file) {
  const li = document.createElement('li');
  li.innerHTML = `<span>${esc(file.name)}</span><progress max="100" value="0"></progress><span class="msg muted"></span>`;
  $('#uploads').prepend(li);
  return { bar: $('progress', li), msg: $('.msg', li) };
}

function xhr(method, url, body, headers, onProgress) {
  return new Promise((resolve, reject) => {
    const x = new XMLHttpRequest();
    x.open(method, url);
    for (const [k, v] of Object.entries(headers || {})) x.setRequestHeader(k, v);
    x.upload.onprogress = (e) => e.lengthComputable && onProgress(e.loaded, e.total);
    x.onload = () => resolve(x);
    x.onerror = () => reject(new Error('network error'));
    x.send(body);
  });
}

async function upload(file) {
  const row = uploadRow(file), opts = formOptions(), c = S.config;
  const key = sessionStorage.getItem(KEY);
  const show = (loaded, total) => {
    row.bar.value = (100 * loaded) / total;
    row.msg.textContent = `${(loaded / 2 ** 20).toFixed(1)} / ${(total / 2 ** 20).toFixed(1)} MiB`;
  };
  try {
    if (file.size > c.max_upload_bytes) throw new Error(`over the limit of ${c.max_upload_bytes} bytes`);
    let job;
    if (c.presigned_uploads && file.size > 2 * c.upload_part_bytes) {
      job = await presigned(file, opts, show);
    } else {
      const fd = new FormData();
      for (const [k, v] of Object.entries(opts)) fd.append(k, String(v));
      const gt = $('#options input[name=gt_mesh]').files[0];
      if (gt) fd.append('gt_mesh', gt, gt.name);
      fd.append('file', file, file.name);
      const x = await xhr('POST', '/v1/jobs', fd, { 'X-API-Key': key }, show);
      const body = JSON.parse(x.responseText || '{}');
      if (x.status !== 202) throw new Error(`${x.status}: ${detail(body)}`);
      job = body;
    }
    row.bar.value = 100;
    row.msg.innerHTML = `queued as <a href="#/job/${esc(job.id)}">${esc(job.id)}</a>`;
    refreshList();
  } catch (e) {
    row.msg.className = 'msg error'; row.msg.textContent = e.message;
  }
}

// Large scans on S3: parts PUT straight to storage (presigned), then complete.
async function presigned(file, opts, show) {
  const body = { ...opts, filename: file.name, size: file.size };
  body.formats = opts.formats.split(',');
  if (body.tags) body.tags = body.tags.split(',');
  const up = await (await api('/v1/uploads', { method: 'POST', json: body })).json();
  let done = 0;
  for (const part of up.parts) {
    const a = (part.part_number - 1) * up.part_size;
    const blob = file.slice(a, Math.min(file.size, a + up.part_size));
    const x = await xhr('PUT', part.url, blob, {}, (l) => show(done + l, file.size));
    if (x.status >= 300) throw new Error(`part ${part.part_number}: storage answered ${x.status}`);
    done += blob.size;
  }
  return (await api(up.complete_url, { method: 'POST' })).json();
}

// ---- job list ----------------------------------------------------------------
function eta(job) {
  if (job.state !== 'running' || !job.started_at || !(job.progress > 0)) return '';
  const elapsed = (Date.now() - Date.parse(job.started_at)) / 1000;
  const left = (elapsed * (100 - job.progress)) / job.progress;
  return left < 90 ? `ETA ${Math.round(left)} s` : `ETA ${Math.round(left / 60)} min`;
}

function timings(t) {
  const keys = ['read', 'patch', 'udf', 'extract', 'total', 'wall'];
  return keys.filter((k) => t && t[k] !== undefined).map((k) => `${k} ${fmt(t[k], 1)}`).join(' · ');
}

function quality(m) {
  const out = [];
  if (m && m.self_check && m.self_check.coverage !== undefined) out.push(`coverage ${fmt(100 * m.self_check.coverage, 1)} %`);
  if (m && m.vertex_distance && m.vertex_distance.p95 !== undefined) out.push(`dist p95 ${fmt(m.vertex_distance.p95, 3)} m`);
  if (m && m.gt) out.push(`CD ${fmt(m.gt.cd, 3)} F1 ${fmt(m.gt['f1_0.01'], 3)} NC ${fmt(m.gt.nc, 3)}`);
  return out.join(' · ');
}

const hasMesh = (job) => (job.artifacts || []).some((a) => a.kind === 'mesh');

function actions(job) {
  const b = [];
  if (ACTIVE.has(job.state)) b.push(`<button data-act="cancel" data-id="${job.id}">cancel</button>`);
  if (job.state === 'failed' || job.state === 'cancelled') b.push(`<button data-act="retry" data-id="${job.id}">retry</button>`);
  b.push(`<button data-act="delete" data-id="${job.id}">delete</button>`);
  return b.join('');
}

async function refreshList() {
  const q = new URLSearchParams({ limit: '100' });
  const st = $('#f-state').value, tag = $('#f-tag').value.trim();
  if (st) q.set('state', st);
  if (tag) q.set('tag', tag);
  let jobs;
  try { jobs = (await (await api(`/v1/jobs?${q}`)).json()).items || []; } catch (e) { return; }
  $('#jobs-empty').hidden = jobs.length > 0;
  $('#jobs tbody').innerHTML = jobs.map((j) => `<tr data-id="${j.id}" data-state="${j.state}">
    <td><input type="checkbox" class="sel" data-id="${j.id}" ${S.selected.has(j.id) ? 'checked' : ''} ${hasMesh(j) ? '' : 'disabled'}></td>
    <td><a href="#/job/${j.id}">${esc(j.name || j.input?.filename || j.id)}</a><br><span class="small muted">${j.id}${
      (j.tags || []).length ? ' · ' + j.tags.map(esc).join(', ') : ''}</span></td>
    <td><span class="state ${j.state}">${j.state}</span></td>
    <td>${esc(j.stage || '')}</td>
    <td>${ACTIVE.has(j.state) ? `<progress max="100" value="${j.progress || 0}"></progress> ${fmt(j.progress, 0)} % ${eta(j)}` : ''}</td>
    <td class="small">${timings(j.timings)}</td>
    <td class="small">${quality(j.metrics)}${j.error ? `<br><span class="error">${esc(j.error)}</span>` : ''}</td>
    <td>${actions(j)}</td></tr>`).join('');
}

async function act(kind, id) {
  try {
    if (kind === 'cancel') await api(`/v1/jobs/${id}/cancel`, { method: 'POST' });
    if (kind === 'retry') await api(`/v1/jobs/${id}/retry`, { method: 'POST' });
    if (kind === 'delete') {
      if (!confirm(`Delete job ${id} and all its files?`)) return;
      await api(`/v1/jobs/${id}`, { method: 'DELETE' });
      S.selected.delete(id); selectionChanged();
    }
  } catch (e) { alert(e.message); }
  refreshList();
}

function selectionChanged() {
  $('#sel-count').textContent = `${S.selected.size} selected`;
  $('#bulk').disabled = S.selected.size === 0;
}

async function save(path, filename, opts) {
  const blob = await (await api(path, opts)).blob();
  const a = document.createElement('a');
  a.href = URL.createObjectURL(blob); a.download = filename;
  document.body.appendChild(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}

// ---- job page ----------------------------------------------------------------
function artifactUrl(id, a) {
  if (a.url) return a.url;
  if (a.kind === 'mesh') return `/v1/jobs/${id}/mesh?format=${a.name.split('.').pop()}`;
  if (a.name === 'report.json') return `/v1/jobs/${id}/report`;
  return `/v1/jobs/${id}/artifacts/${a.name}`;
}

function renderDetails(job) {
  const m = job.metrics || {}, vd = m.vertex_distance || {};
  const downloads = (job.artifacts || []).filter((a) => a.kind === 'mesh' || a.kind === 'report')
    .map((a) => `<button data-get="${esc(artifactUrl(job.id, a))}" data-name="${esc(job.id + '-' + a.name)}">${esc(a.name)}</button>`).join('');
  $('#job-details').innerHTML = `<h2>${esc(job.name || job.input?.filename || job.id)}</h2>
    <dl><dt>id</dt><dd>${job.id}</dd><dt>state</dt><dd><span class="state ${job.state}" id="job-state">${job.state}</span> ${esc(job.stage || '')}
      ${ACTIVE.has(job.state) ? `${fmt(job.progress, 0)} % ${eta(job)}` : ''}</dd>
    <dt>input</dt><dd>${esc(job.input?.filename)}</dd><dt>options</dt><dd>${esc(JSON.stringify(job.options))}</dd>
    <dt>tags</dt><dd>${esc((job.tags || []).join(', '))}</dd>
    <dt>timings</dt><dd>${timings(job.timings)}</dd>
    <dt>counts</dt><dd>${job.counts?.points_input ?? '–'} points, ${job.counts?.vertices ?? '–'} vertices, ${job.counts?.faces ?? '–'} faces</dd>
    <dt>quality</dt><dd>${quality(m)}</dd>
    <dt>distance</dt><dd>${vd.p50 !== undefined ? `p50 ${fmt(vd.p50, 4)} · p95 ${fmt(vd.p95, 4)} · max ${fmt(vd.max, 4)} m` : '–'}</dd>
    ${(job.warnings || []).length ? `<dt>warnings</dt><dd class="error">${job.warnings.map(esc).join('<br>')}</dd>` : ''}
    ${job.error ? `<dt>error</dt><dd class="error">${esc(job.error)}</dd>` : ''}</dl>
    <div class="downloads">${downloads}</div>
    ${hasMesh(job) ? `<label><input type="checkbox" id="job-sel" ${S.selected.has(job.id) ? 'checked' : ''}> in the bulk zip selection</label>` : ''}`;
  const sel = $('#job-sel');
  if (sel) sel.onchange = () => { sel.checked ? S.selected.add(job.id) : S.selected.delete(job.id); selectionChanged(); };
}

function legend(scale, max) {
  const stops = S.config.colormap;
  const css = stops.map(([p, c]) => `rgb(${c.join(',')}) ${100 * p}%`).join(', ');
  $('#legend-bar').style.background = `linear-gradient(to right, ${css})`;
  $('#legend-ticks').innerHTML = [0, 0.25, 0.5, 0.75, 1].map((t) => `<span>${(t * scale).toPrecision(3)}${t === 1 ? '+' : ''}</span>`).join('');
  $('#legend-note').textContent = `0 m to the 95th percentile (${scale.toPrecision(3)} m); the farthest vertex is ${max.toPrecision(3)} m from any input point.`;
  $('#legend').hidden = false;
}

async function loadViewer(job) {
  const box = $('#viewer'), msg = $('#viewer-msg');
  if (S.viewer) { S.viewer.dispose(); S.viewer = null; }
  box.dataset.state = 'loading';
  const formats = (job.artifacts || []).filter((a) => a.kind === 'mesh').map((a) => a.name);
  if (!formats.includes('mesh.ply')) {
    msg.textContent = formats.length ? 'the viewer shows PLY meshes: this job has none' : 'no mesh yet';
    box.dataset.state = 'none';
    return;
  }
  msg.textContent = 'Loading mesh…';
  const buf = await (await api(`/v1/jobs/${job.id}/mesh?format=ply`)).arrayBuffer();
  const full = parsePly(buf), mesh = decimate(full);
  const v = new Viewer(box);
  S.viewer = v;
  v.setMesh(mesh, S.config.colormap);
  $('#v-info').textContent = `${mesh.faces.length / 3} faces shown${mesh.decimated ? ` (decimated from ${full.faces.length / 3})` : ''}`;
  if (full.values) {
    let max = 0; for (const x of full.values) max = Math.max(max, x);
    legend(v.scale, max);
  } else { $('#legend').hidden = true; }
  msg.textContent = '';
  try {
    const pts = parsePly(await (await api(`/v1/jobs/${job.id}/artifacts/preview/points.ply`)).arrayBuffer());
    v.setPoints(pts.positions);
    v.setPointsVisible($('#v-points').checked);
  } catch (e) { /* older jobs have no preview */ }
  v.setWireframe($('#v-wire').checked);
  v.setColoured($('#v-colour').checked);
  box.dataset.state = 'drawn';
}

async function showJob(id) {
  $('#list-view').hidden = true; $('#job-view').hidden = false;
  $('#legend').hidden = true; $('#v-info').textContent = '';
  S.jobId = id;
  let shown = null;
  const tick = async () => {
    if (S.jobId !== id) return;
    let job;
    try { job = await (await api(`/v1/jobs/${id}`)).json(); } catch (e) { $('#job-details').textContent = e.message; return; }
    renderDetails(job);
    if (hasMesh(job) && shown !== 'mesh') { shown = 'mesh'; await loadViewer(job); }
    else if (!hasMesh(job) && shown === null) { shown = 'none'; $('#viewer-msg').textContent = ACTIVE.has(job.state) ? 'the mesh appears here when the job ends' : 'no mesh'; }
    if (!ACTIVE.has(job.state)) clearInterval(S.timer);
  };
  clearInterval(S.timer);
  S.timer = setInterval(tick, 2000);
  await tick();
}

function showList() {
  S.jobId = null;
  if (S.viewer) { S.viewer.dispose(); S.viewer = null; }
  $('#job-view').hidden = true; $('#list-view').hidden = false;
  clearInterval(S.timer);
  S.timer = setInterval(refreshList, 2000);
  refreshList();
}

function route() {
  if (!sessionStorage.getItem(KEY)) return signOut();
  const m = location.hash.match(/^#\/job\/([0-9a-f]+)/);
  if (m) showJob(m[1]); else showList();
}

// ---- wiring ------------------------------------------------------------------
function wire() {
  $('#signin-form').addEventListener('submit', async (e) => {
    e.preventDefault();
    try { await signIn($('#key').value.trim()); $('#key').value = ''; await start(); } catch (err) { $('#signin-error').textContent = err.message; }
  });
  $('#signout').onclick = () => signOut();
  const drop = $('#drop');
  drop.addEventListener('dragover', (e) => { e.preventDefault(); drop.classList.add('over'); });
  drop.addEventListener('dragleave', () => drop.classList.remove('over'));
  drop.addEventListener('drop', (e) => { e.preventDefault(); drop.classList.remove('over'); addFiles(e.dataTransfer.files); });
  $('#files').addEventListener('change', (e) => { addFiles(e.target.files); e.target.value = ''; });
  $('#f-state').addEventListener('change', refreshList);
  $('#f-tag').addEventListener('input', refreshList);
  $('#jobs').addEventListener('click', (e) => {
    const b = e.target.closest('button[data-act]');
    if (b) act(b.dataset.act, b.dataset.id);
  });
  $('#jobs').addEventListener('change', (e) => {
    if (!e.target.classList.contains('sel')) return;
    e.target.checked ? S.selected.add(e.target.dataset.id) : S.selected.delete(e.target.dataset.id);
    selectionChanged();
  });
  $('#bulk').onclick = () => save('/v1/downloads', 'geola-meshes.zip', {
    method: 'POST', json: { ids: [...S.selected], formats: ['ply'], include_report: true } }).catch((e) => alert(e.message));
  $('#job-details').addEventListener('click', (e) => {
    const b = e.target.closest('button[data-get]');
    if (b) save(b.dataset.get, b.dataset.name).catch((err) => alert(err.message));
  });
  $('#v-wire').onchange = (e) => S.viewer && S.viewer.setWireframe(e.target.checked);
  $('#v-points').onchange = (e) => S.viewer && S.viewer.setPointsVisible(e.target.checked);
  $('#v-colour').onchange = (e) => S.viewer && S.viewer.setColoured(e.target.checked);
  window.addEventListener('hashchange', route);
}

async function boot() {
  wire();
  S.config = await (await fetch('/v1/dashboard/config')).json();
  $('#f-state').innerHTML += S.config.states.map((s) => `<option>${esc(s)}</option>`).join('');
  if (sessionStorage.getItem(KEY)) start(); else signOut();
}

boot();
