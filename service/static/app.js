// mslnet dashboard: submit clouds, watch jobs, look at the sharp points in 3D.
// Plain ES module, no build step. Talks only to the API that serves it (DESIGN.md §5).
import * as THREE from 'three';
import { OrbitControls } from '/static/vendor/three/OrbitControls.js';

const $ = (selector) => document.querySelector(selector);
const KEY_STORAGE = 'mslnet.apiKey';
const ACTIVE = new Set(['queued', 'running']);
const POLL_ACTIVE_MS = 1000, POLL_IDLE_MS = 5000;
const LIST_PAGE = 200;  // jobs listed at first, and added by each "show more"

const state = {
  info: null,          // GET /v1/info
  jobs: new Map(),     // id -> job record, as last listed
  openId: null,        // the job in the viewer
  listed: LIST_PAGE,   // how many of the newest jobs the list shows
  pollTimer: null,
  refreshing: false, again: false, listFailed: false,
  wantedId: null,      // the job in the URL (#job=<id>) to reopen after a reload
  authBlocked: false,  // stop calling the API until the key changes
};

// ---------------------------------------------------------------------------------------- API
class ApiError extends Error {
  constructor(status, code, message) { super(message); this.status = status; this.code = code; }
}

function authHeaders() {
  const key = localStorage.getItem(KEY_STORAGE);
  return key ? { Authorization: `Bearer ${key}` } : {};
}

async function api(path, options = {}) {
  const response = await fetch(path, { ...options, headers: { ...authHeaders(), ...options.headers } });
  if (!response.ok) throw await errorOf(response);
  return response;
}

// Every error answer is an RFC 9457 problem document: { type, title, status, detail, code }.
function problemOf(status, text, fallback) {
  let code = `http_${status}`, message = fallback || `HTTP ${status}`;
  try {
    const body = JSON.parse(text);
    if (body && typeof body.detail === 'string') ({ code = code, detail: message } = body);
  } catch { /* not JSON */ }
  return new ApiError(status, code, message);
}

async function errorOf(response) {
  return problemOf(response.status, await response.text(), response.statusText || 'request failed');
}

/** Show one line in the notice box ('' hides it). With ``append``, the line joins those already
 *  shown (the last five), so files refused together are each named, and a later 'info' line
 *  (an upload cancelled) does not wipe out their refusals; the box is red while any line is. */
function notify(message, kind = 'error', append = false) {
  const box = $('#notice'), lines = $('#notice-lines');
  if (!(append && !box.hidden)) lines.replaceChildren();
  if (message) {
    const line = document.createElement('div');
    line.textContent = message;
    line.className = kind;
    lines.append(line);
    while (lines.childElementCount > 5) lines.firstChild.remove();
  }
  box.className = lines.querySelector('.error') ? 'error' : 'info';
  box.hidden = !lines.firstChild;
}

function handleAuth(error) {
  if (error instanceof ApiError && error.status === 401) {
    state.authBlocked = true;
    $('#auth-state').textContent = error.message;
    return true;
  }
  return false;
}

// ----------------------------------------------------------------------------------- job list
async function refresh() {
  if (state.refreshing) { state.again = true; return; }  // one poll chain at a time
  clearTimeout(state.pollTimer);
  if (state.authBlocked) return;
  state.refreshing = true;
  try {
    const list = await listJobs(state.listed);
    const jobs = new Map(list.jobs.map((job) => [job.id, job]));
    for (const id of new Set([state.openId, state.wantedId])) {  // beyond the pages listed
      if (!id || jobs.has(id) || list.total <= list.jobs.length) continue;
      const more = await fetchJob(id);
      if (more) jobs.set(more.id, more);
    }
    state.jobs = jobs;
    if (state.listFailed) { state.listFailed = false; notify(''); }
    $('#auth-state').textContent = '';
    $('#jobs-total').textContent = list.total ? `(${list.total})` : '';
    renderJobs();
    const older = list.total - list.jobs.length;
    $('#jobs-more').hidden = older <= 0;
    $('#jobs-more-count').textContent = `${list.jobs.length.toLocaleString()} of ${list.total.toLocaleString()} shown`;
    $('#jobs-more button').textContent = `show ${Math.min(older, LIST_PAGE).toLocaleString()} older`;
    if (state.openId && !jobs.has(state.openId)) {
      closeViewer();
      notify('The job shown in the viewer was deleted.', 'info');
    }
    if (state.wantedId && jobs.get(state.wantedId)?.state === 'succeeded') openViewer(state.wantedId);
    state.wantedId = null;
  } catch (error) {
    if (handleAuth(error)) return;
    state.listFailed = true;
    notify(`Cannot list jobs: ${error.message}`);
  } finally {
    state.refreshing = false;
  }
  if (state.again) { state.again = false; return refresh(); }
  const busy = [...state.jobs.values()].some((job) => ACTIVE.has(job.state));
  state.pollTimer = setTimeout(refresh, busy ? POLL_ACTIVE_MS : POLL_IDLE_MS);
}

/** The newest ``wanted`` jobs and how many there are: pages of at most 500 (the API's limit),
 *  each after the one before by its cursor. */
async function listJobs(wanted) {
  const jobs = [];
  let total = 0, cursor = null;
  do {
    const limit = Math.min(wanted - jobs.length, 500);
    const page = await (await api(`/v1/jobs?limit=${limit}${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ''}`)).json();
    jobs.push(...page.jobs);
    total = page.total;
    cursor = page.next_cursor;
  } while (cursor && jobs.length < wanted);
  return { jobs, total };
}

async function fetchJob(id) {
  // Only for a job beyond the listed page; a 404 here means it was deleted.
  try { return await (await api(`/v1/jobs/${id}`)).json(); } catch { return null; }
}

function duration(job) {
  const start = Date.parse(job.started_at || job.created_at);
  const end = job.finished_at ? Date.parse(job.finished_at) : Date.now();
  if (Number.isNaN(start)) return '';
  const s = Math.max(0, (end - start) / 1000);
  return s < 60 ? `${s.toFixed(1)} s` : `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
}

function renderJobs() {
  const body = $('#job-rows');
  const seen = new Set();
  let previous = null;
  for (const job of state.jobs.values()) {  // newest first, as listed
    seen.add(job.id);
    let row = body.querySelector(`tr[data-job-id="${job.id}"]`);
    if (!row) row = newRow(job.id);
    updateRow(row, job);
    const next = previous ? previous.nextSibling : body.firstChild;
    if (row !== next) body.insertBefore(row, next);
    previous = row;
  }
  for (const row of [...body.querySelectorAll('tr[data-job-id]')]) {
    if (!seen.has(row.dataset.jobId)) row.remove();
  }
  $('#jobs-empty').hidden = state.jobs.size > 0 || !!$('#upload-rows').firstChild;
}

function newRow(id) {
  const row = document.createElement('tr');
  row.dataset.jobId = id;
  row.innerHTML = `<td class="name"><span class="label"></span><span class="error"></span></td>
    <td class="points"></td><td class="state"></td><td class="stage"></td>
    <td><progress max="1" value="0"></progress></td><td class="duration"></td>
    <td class="actions"><button type="button" class="view">view</button>
      <button type="button" class="cancel">cancel</button>
      <button type="button" class="delete">delete</button></td>`;
  row.querySelector('.view').addEventListener('click', () => openViewer(id));
  row.querySelector('.cancel').addEventListener('click', () => act(id, 'cancel'));
  const del = row.querySelector('.delete');
  del.addEventListener('click', () => {  // two clicks: "delete", then "sure?"
    if (del.dataset.armed) { act(id, 'delete'); return; }
    del.dataset.armed = '1';
    del.textContent = 'sure?';
    setTimeout(() => { delete del.dataset.armed; del.textContent = 'delete'; }, 3000);
  });
  return row;
}

function updateRow(row, job) {
  const set = (selector, text) => { const cell = row.querySelector(selector); if (cell.textContent !== text) cell.textContent = text; };
  row.className = `state-${job.state}${job.id === state.openId ? ' open' : ''}`;
  row.dataset.name = job.name || job.input.filename;
  set('.label', job.name || job.input.filename);
  set('.error', job.error ? `${job.error.code}: ${job.error.message}` : '');
  const band = job.parameters.band === 'thin' ? ' (thin)' : '';
  const sharp = job.n_sharp == null ? '' : `, ${job.n_sharp.toLocaleString()} sharp${band}`
    + (job.n_outliers ? `, ${job.n_outliers.toLocaleString()} outliers` : '')
    + (job.n_copies ? `, ${job.n_copies.toLocaleString()} exact copies` : '')
    + (job.noise_factor > 1 ? `, seen ${job.noise_factor}× coarser for its noise` : '');
  set('.points', job.n_points == null ? '' : `${job.n_points.toLocaleString()}${sharp}`);
  set('.state', job.state);
  set('.stage', ACTIVE.has(job.state) ? stageOf(job) : '');
  set('.duration', duration(job));
  const bar = row.querySelector('progress');
  bar.value = job.state === 'succeeded' ? 1 : job.progress;
  bar.title = `${Math.round(100 * bar.value)}%`;
  bar.hidden = !ACTIVE.has(job.state) && job.state !== 'succeeded';  // not left where it stopped
  row.querySelector('.view').hidden = job.state !== 'succeeded';
  row.querySelector('.cancel').hidden = !ACTIVE.has(job.state);
}

/** The stage cell: a tiled job's tile stage counts its tiles ("tiles 2 of 5"), since its
 *  progress moves only when a tile ends; any other stage is its name. */
function stageOf(job) {
  const tiles = job.tiles;
  if (job.stage !== 'tiles' || !tiles) return job.stage || '';
  return `tiles ${tiles.done} of ${tiles.total}` + (tiles.failed ? `, ${tiles.failed} failed` : '');
}

async function act(id, what) {
  try {
    await api(what === 'delete' ? `/v1/jobs/${id}` : `/v1/jobs/${id}/cancel`,
      { method: what === 'delete' ? 'DELETE' : 'POST' });
  } catch (error) {
    if (!handleAuth(error)) notify(`Cannot ${what} the job: ${error.message}`);
  }
  refresh();
}

// ------------------------------------------------------------------------------------- upload
const MIB = 2 ** 20;
const mib = (bytes) => `${(bytes / MIB).toFixed(bytes < 10 * MIB ? 1 : 0)} MiB`;

/** Send one file as a job. Its row sits above the jobs (in ``#upload-rows``, so a poll of the
 *  job list never moves it) and says how much is sent, with a button that stops the upload.
 *  A file larger than the server takes is refused here, before a byte is sent. */
function upload(file) {
  const limit = state.info?.limits?.max_upload_bytes;
  if (limit && file.size > limit) {
    notify(`${file.name} was not sent: it is ${mib(file.size)}, and this server takes files ` +
      `of at most ${mib(limit)}`, 'error', true);
    return;
  }
  const form = new FormData($('#upload-form'));
  for (const [name, value] of [...form.entries()]) if (value === '') form.delete(name);
  form.set('name', file.name);
  form.set('file', file, file.name);
  const row = document.createElement('tr');
  row.className = 'uploading';
  row.dataset.upload = file.name;
  row.innerHTML = '<td class="name"></td><td></td><td class="state">uploading</td><td></td>' +
    '<td><progress max="1" value="0"></progress></td><td></td>' +
    '<td class="actions"><button type="button" class="cancel">cancel</button></td>';
  row.querySelector('.name').textContent = file.name;
  $('#upload-rows').prepend(row);
  $('#jobs-empty').hidden = true;
  const done = () => { row.remove(); $('#jobs-empty').hidden = state.jobs.size > 0 || !!$('#upload-rows').firstChild; };

  const xhr = new XMLHttpRequest();  // XHR for its upload progress events
  xhr.open('POST', '/v1/jobs');
  for (const [name, value] of Object.entries(authHeaders())) xhr.setRequestHeader(name, value);
  xhr.upload.onprogress = (event) => {
    if (!event.lengthComputable) return;
    const fraction = event.loaded / event.total;
    row.querySelector('progress').value = fraction;
    row.querySelector('.state').textContent = `uploading ${Math.floor(100 * fraction)}% of ${mib(event.total)}`;
  };
  xhr.upload.onload = () => {  // every byte is sent: the server reads the file's header now
    row.querySelector('.state').textContent = 'checking';
    row.querySelector('.cancel').hidden = true;
  };
  xhr.onload = () => {
    done();
    if (xhr.status === 202) { refresh(); return; }
    const { message } = problemOf(xhr.status, xhr.responseText);
    if (xhr.status === 401) state.authBlocked = true;
    notify(`${file.name} was refused: ${message}`, 'error', true);
  };
  xhr.onerror = () => { done(); notify(`${file.name}: upload failed (network error)`, 'error', true); };
  xhr.onabort = () => { done(); notify(`${file.name}: upload cancelled; no job was made`, 'info', true); };
  row.querySelector('.cancel').addEventListener('click', () => xhr.abort());
  xhr.send(form);
}

function setupUpload() {
  const input = $('#file-input'), drop = $('#drop');
  input.addEventListener('change', () => {
    for (const file of input.files) upload(file);
    input.value = '';
  });
  for (const type of ['dragenter', 'dragover']) {
    drop.addEventListener(type, (event) => { event.preventDefault(); drop.classList.add('over'); });
  }
  drop.addEventListener('dragleave', () => drop.classList.remove('over'));
  drop.addEventListener('drop', (event) => {
    event.preventDefault();
    drop.classList.remove('over');
    for (const file of event.dataTransfer.files) upload(file);
  });
}

// --------------------------------------------------------------------------------- PLY reader
const PLY_TYPES = {
  char: [1, 'getInt8'], int8: [1, 'getInt8'], uchar: [1, 'getUint8'], uint8: [1, 'getUint8'],
  short: [2, 'getInt16'], int16: [2, 'getInt16'], ushort: [2, 'getUint16'], uint16: [2, 'getUint16'],
  int: [4, 'getInt32'], int32: [4, 'getInt32'], uint: [4, 'getUint32'], uint32: [4, 'getUint32'],
  float: [4, 'getFloat32'], float32: [4, 'getFloat32'], double: [8, 'getFloat64'], float64: [8, 'getFloat64'],
};

/** The service's binary PLY -> { count, positions (centred Float32Array), sharpness, threshold,
 *  outlier (Uint8Array: 1 for a point the job flagged as a stray, all 0 when the file says none),
 *  outliers (how many) }. */
export function parsePly(buffer) {
  const head = new TextDecoder('latin1').decode(new Uint8Array(buffer, 0, Math.min(buffer.byteLength, 1 << 16)));
  const end = head.indexOf('end_header');
  if (!head.startsWith('ply') || end < 0) throw new Error('not a PLY file');
  const lines = head.slice(0, end).split(/\r?\n/);
  if (!lines.includes('format binary_little_endian 1.0')) throw new Error('not a binary little-endian PLY');
  const props = {};
  let count = 0, stride = 0, inVertex = false, threshold = null;
  for (const line of lines) {
    const words = line.trim().split(/\s+/);
    if (words[0] === 'comment') {
      const match = /threshold=([0-9.eE+-]+)/.exec(line);
      if (match) threshold = Number(match[1]);
    } else if (words[0] === 'element') {
      if (inVertex) break;  // elements after the vertices are not needed
      if (words[1] !== 'vertex' && words[2] !== '0') throw new Error('PLY elements before the vertices');
      inVertex = words[1] === 'vertex';
      if (inVertex) count = Number(words[2]);
    } else if (words[0] === 'property' && inVertex) {
      const type = PLY_TYPES[words[1]];
      if (!type) throw new Error(`unsupported PLY property: ${line}`);
      props[words[2]] = { offset: stride, getter: type[1] };
      stride += type[0];
    }
  }
  for (const name of ['x', 'y', 'z', 'sharpness']) if (!props[name]) throw new Error(`PLY has no ${name}`);
  const start = head.indexOf('\n', end) + 1;
  if (start + count * stride > buffer.byteLength) throw new Error('PLY is truncated');
  const view = new DataView(buffer, start);
  const positions = new Float32Array(3 * count), sharpness = new Float32Array(count);
  const [x, y, z, s] = ['x', 'y', 'z', 'sharpness'].map((name) => props[name]);
  const label = props.sharp;  // the service's labels: above the threshold, less specks
  let labelled = label ? 0 : null;
  const stray = props.outlier, outlier = new Uint8Array(count);
  let outliers = 0;
  const read = (p, at) => view[p.getter](at + p.offset, true);
  // Subtract the first point in double precision: survey coordinates lose nothing in float32.
  const ox = count ? read(x, 0) : 0, oy = count ? read(y, 0) : 0, oz = count ? read(z, 0) : 0;
  for (let i = 0, at = 0; i < count; i++, at += stride) {
    positions[3 * i] = read(x, at) - ox;
    positions[3 * i + 1] = read(y, at) - oy;
    positions[3 * i + 2] = read(z, at) - oz;
    sharpness[i] = read(s, at);
    if (label && read(label, at)) labelled++;
    if (stray && read(stray, at)) { outlier[i] = 1; outliers++; }
  }
  return { count, positions, sharpness, threshold, labelled, outlier, outliers, origin: [ox, oy, oz] };
}

// ------------------------------------------------------------------------------------- viewer
// Colours by sharpness: blues below the threshold, orange to red at and above it.
const COLD = [[0.16, 0.24, 0.45], [0.56, 0.70, 0.86]];
const HOT = [[1.0, 0.62, 0.0], [0.95, 0.08, 0.08]];

function colourOf(value, threshold) {
  const [a, b] = value >= threshold ? HOT : COLD;
  const t = value >= threshold ? (value - threshold) / Math.max(1 - threshold, 1e-6) : value / Math.max(threshold, 1e-6);
  return a.map((c, i) => c + (b[i] - c) * Math.min(Math.max(t, 0), 1));
}

const OUTLIER_GREY = [0.42, 0.44, 0.47];  // the job's outliers (strays): never sharp, apart
const VERTEX_SHADER = `
  attribute float sharpness, outlier;
  uniform float threshold, pointSize, onlySharp, hideOutliers;
  varying float vSharpness, vOutlier;
  void main() {
    vSharpness = sharpness;
    vOutlier = outlier;
    gl_PointSize = pointSize;
    gl_Position = ((onlySharp > 0.5 && sharpness < threshold) || (hideOutliers > 0.5 && outlier > 0.5))
      ? vec4(2.0, 2.0, 2.0, 1.0)  // outside the clip volume: not drawn
      : projectionMatrix * modelViewMatrix * vec4(position, 1.0);
  }`;
const glsl = (c) => `vec3(${c.map((v) => v.toFixed(3)).join(', ')})`;
const FRAGMENT_SHADER = `
  uniform float threshold;
  varying float vSharpness, vOutlier;
  void main() {
    vec3 colour = vOutlier > 0.5 ? ${glsl(OUTLIER_GREY)} : vSharpness >= threshold
      ? mix(${glsl(HOT[0])}, ${glsl(HOT[1])}, clamp((vSharpness - threshold) / max(1.0 - threshold, 1e-6), 0.0, 1.0))
      : mix(${glsl(COLD[0])}, ${glsl(COLD[1])}, clamp(vSharpness / max(threshold, 1e-6), 0.0, 1.0));
    gl_FragColor = vec4(colour, 1.0);
  }`;

export const view = {
  renderer: null, scene: null, camera: null, controls: null, points: null, cloud: null, frame: 0, loading: 0,
  centre: null, curves: null, curveCount: 0,  // the traced curves over the cloud (jobs run with curves)
};
// Curve colours by kind, apart from the cloud's blues and oranges.
export const CURVE_COLOURS = { line: 0x00e5ff, arc: 0x76ff03, circle: 0xff4dff, polyline: 0xffffff };

function setupRenderer() {
  if (view.renderer) return;
  const canvas = $('#canvas');
  view.renderer = new THREE.WebGLRenderer({ canvas, antialias: false });
  view.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
  view.renderer.setClearColor(0x101318);
  view.scene = new THREE.Scene();
  view.camera = new THREE.PerspectiveCamera(50, 1, 0.01, 100);
  view.controls = new OrbitControls(view.camera, canvas);  // left: orbit, wheel: zoom, right: pan
  view.controls.addEventListener('change', requestRender);
  new ResizeObserver(resize).observe($('#canvas-box'));
}

function resize() {
  const box = $('#canvas-box');
  if (!box.clientWidth || !box.clientHeight) return;
  view.renderer.setSize(box.clientWidth, box.clientHeight, false);
  view.camera.aspect = box.clientWidth / box.clientHeight;
  view.camera.updateProjectionMatrix();
  requestRender();
}

function requestRender() {
  if (view.frame) return;
  view.frame = requestAnimationFrame(() => {
    view.frame = 0;
    view.renderer.render(view.scene, view.camera);
    $('#canvas').dataset.rendered = String(Number($('#canvas').dataset.rendered || 0) + 1);
  });
}

/** Draw a parsed cloud (``parsePly``) in the viewer: one THREE.Points, one draw call. */
export function showCloud(cloud) {
  setupRenderer();
  if (view.points) {
    view.scene.remove(view.points);
    view.points.geometry.dispose();
    view.points.material.dispose();
  }
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(cloud.positions, 3));
  geometry.setAttribute('sharpness', new THREE.BufferAttribute(cloud.sharpness, 1));
  geometry.setAttribute('outlier', new THREE.BufferAttribute(cloud.outlier, 1));
  const { centre, radius } = inlierSphere(cloud);  // strays far off do not shrink the part
  geometry.translate(-centre.x, -centre.y, -centre.z);
  view.centre = centre;
  geometry.computeBoundingSphere();  // every point's: what three.js culls by
  const material = new THREE.ShaderMaterial({
    vertexShader: VERTEX_SHADER,
    fragmentShader: FRAGMENT_SHADER,
    uniforms: {
      threshold: { value: 0.5 }, pointSize: { value: 3 }, onlySharp: { value: 0 }, hideOutliers: { value: 0 },
    },
  });
  view.points = new THREE.Points(geometry, material);  // one draw call for the whole cloud
  view.cloud = cloud;
  view.scene.add(view.points);

  view.camera.near = radius / 100;
  view.camera.far = radius * 100;
  view.camera.position.set(radius * 1.3, radius * 1.0, radius * 1.6);
  view.camera.updateProjectionMatrix();
  view.controls.target.set(0, 0, 0);
  view.controls.update();

  $('#threshold').value = cloud.threshold ?? 0.5;
  const strays = $('#outlier-count');
  strays.dataset.count = cloud.outliers;
  strays.textContent = `${cloud.outliers.toLocaleString()} outlier${cloud.outliers === 1 ? '' : 's'} (grey)`;
  $('#outliers-toggle').hidden = !cloud.outliers;
  showCurves(null);
  applyControls();
  resize();
}

/** The sphere the camera frames: around the bounding box of the points that are not outliers
 *  (of every point when all are), as far as the farthest of them; a THREE.Vector3 and a number. */
function inlierSphere(cloud) {
  const p = cloud.positions, out = cloud.outlier, n = cloud.count;
  const all = cloud.outliers === n, low = [Infinity, Infinity, Infinity], high = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < n; i++) {
    if (out[i] && !all) continue;
    for (let k = 0; k < 3; k++) {
      const v = p[3 * i + k];
      if (v < low[k]) low[k] = v;
      if (v > high[k]) high[k] = v;
    }
  }
  if (!(low[0] <= high[0])) return { centre: new THREE.Vector3(), radius: 1 };  // no points
  const centre = new THREE.Vector3((low[0] + high[0]) / 2, (low[1] + high[1]) / 2, (low[2] + high[2]) / 2);
  let far = 0;
  for (let i = 0; i < n; i++) {
    if (out[i] && !all) continue;
    const dx = p[3 * i] - centre.x, dy = p[3 * i + 1] - centre.y, dz = p[3 * i + 2] - centre.z;
    far = Math.max(far, dx * dx + dy * dy + dz * dz);
  }
  return { centre, radius: Math.sqrt(far) || 1 };
}

/** Draw traced curves (the job's curves JSON) over the cloud: one line batch per kind, coloured by
 *  kind; null removes them. The legend counts them; ``data-drawn`` is how many are shown. */
export function showCurves(data) {
  if (view.curves) {
    view.scene.remove(view.curves);
    for (const child of view.curves.children) { child.geometry.dispose(); child.material.dispose(); }
    view.curves = null;
  }
  view.curveCount = 0;
  const legend = $('#curves-legend');
  legend.replaceChildren();
  $('#curves-toggle').hidden = legend.hidden = !data;
  if (!data || !view.cloud) { legend.dataset.drawn = '0'; requestRender(); return; }
  const [ox, oy, oz] = view.cloud.origin, c = view.centre;
  const segments = {}, counts = {};
  for (const curve of data.curves) {
    const p = curve.points;
    if (p.length < 2) continue;
    const list = (segments[curve.kind] ??= []);
    const last = curve.closed ? p.length : p.length - 1;
    for (let i = 0; i < last; i++) {
      for (const q of [p[i], p[(i + 1) % p.length]]) list.push(q[0] - ox - c.x, q[1] - oy - c.y, q[2] - oz - c.z);
    }
    counts[curve.kind] = (counts[curve.kind] || 0) + 1;
    view.curveCount++;
  }
  view.curves = new THREE.Group();
  for (const [kind, list] of Object.entries(segments)) {
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(list), 3));
    const lines = new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ color: CURVE_COLOURS[kind] ?? 0xffffff }));
    lines.name = kind;
    view.curves.add(lines);
  }
  view.scene.add(view.curves);
  for (const kind of Object.keys(CURVE_COLOURS)) {
    if (!counts[kind]) continue;
    const item = document.createElement('span');
    item.dataset.kind = kind;
    item.dataset.count = counts[kind];
    item.innerHTML = '<span class="swatch"></span>';
    item.firstChild.style.background = `#${CURVE_COLOURS[kind].toString(16).padStart(6, '0')}`;
    item.append(`${counts[kind]} ${kind}${counts[kind] === 1 ? '' : 's'}`);
    legend.append(item);
  }
  legend.dataset.total = view.curveCount;
  applyCurveToggle();
}

function applyCurveToggle() {
  if (!view.curves) return;
  view.curves.visible = $('#show-curves').checked;
  $('#curves-legend').dataset.drawn = view.curves.visible ? view.curveCount : 0;
  requestRender();
}

function applyControls() {
  if (!view.points) return;
  const threshold = Number($('#threshold').value);
  const uniforms = view.points.material.uniforms;
  uniforms.threshold.value = threshold;
  uniforms.onlySharp.value = $('#only-sharp').checked ? 1 : 0;
  uniforms.hideOutliers.value = $('#hide-outliers').checked ? 1 : 0;
  $('#outlier-count').dataset.hidden = String(uniforms.hideOutliers.value);
  uniforms.pointSize.value = Number($('#point-size').value) * view.renderer.getPixelRatio();
  let sharp = 0;
  const values = view.cloud.sharpness;
  for (let i = 0; i < values.length; i++) if (values[i] >= threshold) sharp++;
  $('#threshold-value').textContent = threshold.toFixed(3);
  const count = $('#sharp-count');
  count.dataset.count = sharp;
  count.textContent = `${sharp.toLocaleString()} of ${values.length.toLocaleString()} points sharp`;
  // at the job's own threshold, also say what its labels hold (specks dropped)
  const own = view.cloud.labelled != null && Math.abs(threshold - (view.cloud.threshold ?? -1)) < 1e-9;
  count.dataset.labelled = own ? view.cloud.labelled : '';
  if (own && view.cloud.labelled !== sharp) {
    count.textContent += ` (${view.cloud.labelled.toLocaleString()} labelled: specks dropped)`;
  }
  drawColourBar(threshold);
  requestRender();
}

function drawColourBar(threshold) {
  const canvas = $('#colorbar'), g = canvas.getContext('2d');
  for (let x = 0; x < canvas.width; x++) {
    const [r, gr, b] = colourOf(x / (canvas.width - 1), threshold);
    g.fillStyle = `rgb(${r * 255 | 0},${gr * 255 | 0},${b * 255 | 0})`;
    g.fillRect(x, 0, 1, canvas.height);
  }
  const at = Math.round(threshold * (canvas.width - 1));
  g.fillStyle = '#fff';
  g.fillRect(at - 1, 0, 3, canvas.height);
  g.fillStyle = '#000';
  g.fillRect(at, 0, 1, canvas.height);
  canvas.title = `threshold ${threshold.toFixed(2)}`;
}

/** A response's body as an ArrayBuffer, read into one buffer of its Content-Length (a view or
 *  a result is tens of MB: no second copy), calling ``progress(loaded, total)`` as it comes. */
async function bodyOf(response, progress) {
  const total = Number(response.headers.get('content-length'));
  if (!total || !response.body) return response.arrayBuffer();
  const bytes = new Uint8Array(total), reader = response.body.getReader();
  let loaded = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    if (loaded + value.byteLength > total) throw new Error('the answer is longer than its Content-Length');
    bytes.set(value, loaded);
    loaded += value.byteLength;
    progress(loaded, total);
  }
  if (loaded !== total) throw new Error(`the answer ended after ${loaded} of ${total} bytes`);
  return bytes.buffer;
}

async function openViewer(id) {
  const job = state.jobs.get(id);
  if (!job || job.state !== 'succeeded') return;
  state.openId = id;
  history.replaceState(null, '', `#job=${id}`);
  renderJobs();
  $('#viewer').hidden = false;
  $('#viewer-title').textContent = job.name || job.input.filename;
  $('#viewer-status').textContent = 'loading…';
  $('#curl').value = curlCommand(job);
  const ticket = ++view.loading;
  try {
    // a large job's view holds its sharp points and a sample of the rest (MSLNET_VIEW_POINTS)
    const buffer = await bodyOf(await api(`/v1/jobs/${id}/view`), (loaded, total) => {
      if (ticket === view.loading) $('#viewer-status').textContent = `loading ${Math.floor(100 * loaded / total)}% of ${mib(total)}`;
    });
    if (ticket !== view.loading) return;  // another job was opened meanwhile
    const cloud = parsePly(buffer);
    showCloud(cloud);
    $('#viewer-status').textContent = cloud.count < job.n_points
      ? `${cloud.count.toLocaleString()} of ${job.n_points.toLocaleString()} points shown (sharp points first, then an even sample of the rest)`
      : `${cloud.count.toLocaleString()} points`;
    $('#curve-downloads').hidden = !job.links.curves;
    if (job.links.curves) {
      const curves = await (await api(`/v1/jobs/${id}/curves?format=json`)).json();
      if (ticket !== view.loading) return;
      showCurves(curves);
      $('#viewer-status').textContent += `, ${view.curveCount.toLocaleString()} curves`;
    }
    $('#viewer').scrollIntoView({ block: 'nearest' });
  } catch (error) {
    if (ticket !== view.loading) return;
    if (handleAuth(error)) return;
    $('#viewer-status').textContent = `cannot show this job: ${error.message}`;
  }
}

function closeViewer() {
  state.openId = null;
  view.loading++;
  $('#viewer').hidden = true;
  history.replaceState(null, '', location.pathname + location.search);
  renderJobs();
}

function curlCommand(job) {
  const stem = (job.name || job.input.filename || job.id).replace(/\.[^.]*$/, '').replace(/[^\w.-]+/g, '_');
  const auth = state.info && state.info.auth_required ? '-H "Authorization: Bearer $MSLNET_API_KEY" ' : '';
  return `curl -fsS ${auth}-o ${stem}.sharp.ply "${location.origin}/v1/jobs/${job.id}/result?format=ply"`;
}

/** Save one of the open job's files. On a server without keys the browser fetches it itself (a
 *  plain link: streamed to disk, in its own downloads list), once a HEAD has said it is there.
 *  With keys the page must send the key, so it fetches the file; its button says how much has
 *  come ("45% of 300 MiB") and takes no second click meanwhile. */
async function download(format, what = 'result', button = null) {
  const id = state.openId;
  if (!id || button?.disabled) return;
  const path = `/v1/jobs/${id}/${what}?format=${format}`;
  const save = (href, name) => {
    const link = document.createElement('a');
    link.href = href;
    link.download = name;
    document.body.append(link);
    link.click();
    link.remove();
  };
  const label = button?.textContent;
  try {
    if (state.info && !state.info.auth_required) {
      const head = await fetch(path, { method: 'HEAD' });
      if (!head.ok) await (await api(path)).body?.cancel();  // a HEAD has no body to say why: ask again
      save(path, '');  // '': the name the server gives (Content-Disposition)
      return;
    }
    if (button) { button.disabled = true; button.textContent = `${label} …`; }
    const response = await api(path);
    // the UTF-8 filename* where given, else the ASCII filename (its fallback, RFC 6266)
    const disposition = response.headers.get('content-disposition') || '';
    const utf8 = /filename\*=UTF-8''([^;\s]+)/i.exec(disposition);
    const plain = /filename="?([^";]+)"?/i.exec(disposition);
    const name = utf8 ? decodeURIComponent(utf8[1]) : plain?.[1];
    const bytes = await bodyOf(response, (loaded, total) => {
      if (button) button.textContent = `${label} ${Math.floor(100 * loaded / total)}% of ${mib(total)}`;
    });
    const href = URL.createObjectURL(new Blob([bytes]));
    save(href, name || `${id}.${what === 'curves' ? 'curves' : 'sharp'}.${format}`);
    setTimeout(() => URL.revokeObjectURL(href), 60_000);
  } catch (error) {
    if (!handleAuth(error)) notify(`Cannot download ${format.toUpperCase()}: ${error.message}`);
  } finally {
    if (button && label != null) { button.disabled = false; button.textContent = label; }
  }
}

async function copyCurl() {
  const field = $('#curl');
  try {
    await navigator.clipboard.writeText(field.value);
  } catch {  // no clipboard API outside secure contexts: select it for Ctrl+C
    field.select();
    document.execCommand('copy');
  }
  $('#copy-curl').textContent = 'copied';
  setTimeout(() => { $('#copy-curl').textContent = 'copy'; }, 1500);
}

function setupViewer() {
  for (const id of ['#threshold', '#only-sharp', '#hide-outliers', '#point-size']) {
    $(id).addEventListener('input', applyControls);
  }
  $('#viewer-close').addEventListener('click', closeViewer);
  $('#copy-curl').addEventListener('click', copyCurl);
  for (const button of document.querySelectorAll('button[data-format]')) {
    button.addEventListener('click', () => download(button.dataset.format, 'result', button));
  }
  for (const button of document.querySelectorAll('button[data-curves]')) {
    button.addEventListener('click', () => download(button.dataset.curves, 'curves', button));
  }
  $('#show-curves').addEventListener('input', applyCurveToggle);
}

// --------------------------------------------------------------------------------------- start
async function start() {
  setupUpload();
  setupViewer();
  $('#notice-close').addEventListener('click', () => notify(''));
  $('#jobs-more button').addEventListener('click', () => { state.listed += LIST_PAGE; refresh(); });
  const keyField = $('#api-key');
  keyField.value = localStorage.getItem(KEY_STORAGE) || '';
  keyField.addEventListener('change', () => {
    const key = keyField.value.trim();
    if (key) localStorage.setItem(KEY_STORAGE, key); else localStorage.removeItem(KEY_STORAGE);
    state.authBlocked = false;
    notify('');
    refresh();
  });
  try {
    state.info = await (await fetch('/v1/info')).json();
    $('#version').textContent = state.info.version;
    $('#model').textContent = `model ${state.info.model.name} ${state.info.model.version}`;
    $('#formats').textContent = `formats: ${state.info.input_formats.join(', ')}; up to ` +
      `${Math.round(state.info.limits.max_upload_bytes / 2 ** 20)} MiB, ` +
      `${state.info.limits.max_points.toLocaleString()} points`;
  } catch (error) {
    notify(`Cannot reach the API: ${error.message}`);
  }
  if (state.info && state.info.auth_required && !localStorage.getItem(KEY_STORAGE)) {
    state.authBlocked = true;
    $('#auth-state').textContent = 'this server needs an API key';
    keyField.focus();
  }
  document.addEventListener('visibilitychange', () => { if (!document.hidden) refresh(); });
  const wanted = /^#job=([0-9a-f]+)$/.exec(location.hash);
  state.wantedId = wanted ? wanted[1] : null;  // reopened once the jobs are listed
  refresh();
}

start();
