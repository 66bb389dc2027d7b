// depthkit serve's page: a photo in, its depth shown in 2-D and 3-D, the results downloadable.
// It only calls the server's public API (GET /v1/models, POST /v1/depth); see docs/serve.md.

const $ = (id) => document.getElementById(id);
const KEY_STORE = 'depthkit.apiKey';
const RETRIES = 8; // 429 (queue full) and 503 (model loading) are retried after Retry-After

const state = {
  file: null,
  stem: 'photo',
  npy: null, // the .npy bytes, as the server sent them
  depth: null, // Float32Array, row-major
  width: 0,
  height: 0,
  kind: 'relative',
  dataRange: [0, 0],
  robustRange: [0, 0],
  range: [0, 0],
  colormaps: {}, // name -> Uint8Array(768), the library's tables
  cmap: 'spectral',
  view: '2d',
  viewer: null,
  request: null, // the XMLHttpRequest in flight
  generation: 0, // bumps with each photo, so that a stale answer is ignored
};

/** An error the page shows: a title and a message (the server's JSON error when there is one). */
class PageError extends Error {
  constructor(title, message, status = 0, code = '') {
    super(message);
    this.title = title;
    this.status = status;
    this.code = code;
  }
}

function setState(s) {
  document.body.dataset.state = s;
}

// ---------------------------------------------------------------- the API key

function apiKey() {
  try {
    return sessionStorage.getItem(KEY_STORE) || '';
  } catch {
    return '';
  }
}

function authHeaders() {
  const key = apiKey();
  return key ? { Authorization: `Bearer ${key}` } : {};
}

function showKeyPanel(message) {
  $('key-panel').hidden = false;
  $('key-button').hidden = false;
  if (message) $('key-label').textContent = message;
  $('key-input').focus();
}

$('key-form').addEventListener('submit', (e) => {
  e.preventDefault();
  const key = $('key-input').value.trim();
  if (!key) return;
  try {
    sessionStorage.setItem(KEY_STORE, key);
  } catch {
    /* storage refused: the key lasts until the page reloads */
  }
  $('key-input').value = '';
  $('key-panel').hidden = true;
  hideError();
  loadModel();
});
$('key-forget').addEventListener('click', () => {
  try {
    sessionStorage.removeItem(KEY_STORE);
  } catch {
    /* nothing stored */
  }
  $('key-label').textContent = 'Key forgotten. Enter a key:';
});
$('key-button').addEventListener('click', () => {
  const panel = $('key-panel');
  panel.hidden = !panel.hidden;
  if (!panel.hidden) $('key-input').focus();
});

// ---------------------------------------------------------------- errors and status

/** The server's JSON error (`{"error": {"code", "message"}}`), else the status line. */
function errorFrom(status, bodyText, what) {
  let code = '';
  let message = '';
  try {
    const j = JSON.parse(bodyText);
    if (j && typeof j.error === 'object') {
      code = j.error.code || '';
      message = j.error.message || '';
    } else if (j && typeof j.error === 'string') {
      message = j.error;
    }
  } catch {
    message = bodyText.slice(0, 300);
  }
  const titles = {
    400: 'The server could not read this image.',
    401: 'The server needs an API key.',
    413: 'The photo is too large for this server.',
    415: 'The server does not take this kind of file.',
    422: 'The model cannot take this image.',
    429: 'The server is busy.',
    503: 'The server is not ready.',
  };
  const title = titles[status] || `${what} failed (HTTP ${status}).`;
  return new PageError(title, message || `HTTP ${status}`, status, code);
}

function showError(err) {
  const e = err instanceof PageError ? err : new PageError('Something went wrong.', String(err && err.message || err));
  $('error-title').textContent = e.title;
  $('error-text').textContent = e.code ? `${e.message} (${e.code})` : e.message;
  $('error').hidden = false;
  $('error').dataset.code = e.code;
  $('error').dataset.status = String(e.status);
  if (e.status === 401) showKeyPanel('The server refused the request: enter its API key.');
}

function hideError() {
  $('error').hidden = true;
}
$('error-close').addEventListener('click', hideError);

function pending(text, progress) {
  $('pending').hidden = text === null;
  if (text === null) return;
  $('pending-text').textContent = text;
  const bar = $('progress');
  bar.classList.toggle('busy', progress === undefined);
  $('progress-bar').style.width = progress === undefined ? '' : `${Math.round(progress * 100)}%`;
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

// ---------------------------------------------------------------- the model

async function loadModel() {
  let r;
  try {
    r = await fetch('/v1/models', { headers: authHeaders(), cache: 'no-store' });
  } catch {
    modelLine('down', 'Cannot reach the server');
    setTimeout(loadModel, 3000);
    return;
  }
  if (r.status === 401) {
    await r.text();
    modelLine('down', 'API key needed');
    showKeyPanel(apiKey() ? 'The server refused that key. Enter the key again:' : 'This server needs an API key.');
    return;
  }
  if (!r.ok) {
    modelLine('down', `The server answered HTTP ${r.status}`);
    return;
  }
  const m = (await r.json()).models[0];
  const limits = [];
  if (m.max_body_bytes) limits.push(`up to ${formatBytes(m.max_body_bytes)}`);
  if (m.max_image_pixels) limits.push(`${(m.max_image_pixels / 1e6).toLocaleString()} megapixels`);
  $('limits').textContent = `JPEG, PNG, WebP, BMP, TIFF… ${limits.join(', ')}. The photo goes to this server only.`;
  if (m.ready) {
    modelLine('ready', null, m);
    if (document.body.dataset.state === 'starting') setState('idle');
  } else {
    modelLine('loading', `Loading model ${m.name}…`);
    setTimeout(loadModel, 1000);
  }
}

function modelLine(status, text, m) {
  $('model-dot').className = `dot ${status}`;
  const el = $('model-text');
  if (m) {
    el.replaceChildren();
    const b = document.createElement('b');
    b.textContent = m.name;
    el.append(b, ` · ${m.kind} depth · ready`);
    el.title = m.source || '';
  } else {
    el.textContent = text;
  }
}

function formatBytes(n) {
  return n >= 1 << 20 ? `${Math.round(n / (1 << 20))} MB` : `${Math.round(n / 1024)} KB`;
}

async function loadColormaps() {
  const r = await fetch('/assets/colormaps.json');
  const j = await r.json();
  const select = $('cmap');
  for (const m of j.colormaps) {
    state.colormaps[m.name] = Uint8Array.from(m.lut);
    const o = document.createElement('option');
    o.value = m.name;
    o.textContent = m.label;
    select.append(o);
  }
  state.cmap = j.default;
  select.value = j.default;
}

// ---------------------------------------------------------------- requests

/**
 * POST the photo to /v1/depth?output=OUTPUT; resolves to { body: ArrayBuffer, headers }.
 * Reports upload progress, retries 429 and 503 after their Retry-After.
 */
async function postDepth(file, output, onProgress) {
  for (let attempt = 0; ; attempt++) {
    try {
      return await postOnce(file, output, onProgress);
    } catch (e) {
      const retryable = e instanceof PageError && (e.status === 429 || e.status === 503) && e.retryAfter;
      if (!retryable || attempt >= RETRIES) throw e;
      onProgress('retry', e);
      await sleep(e.retryAfter * 1000);
    }
  }
}

function postOnce(file, output, onProgress) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    state.request = xhr;
    xhr.open('POST', `/v1/depth?output=${encodeURIComponent(output)}`);
    xhr.responseType = 'arraybuffer';
    for (const [k, v] of Object.entries(authHeaders())) xhr.setRequestHeader(k, v);
    const type = /^image\//.test(file.type) ? file.type : 'application/octet-stream';
    xhr.setRequestHeader('Content-Type', type);
    xhr.upload.onprogress = (e) => e.lengthComputable && onProgress('upload', e.loaded / e.total);
    xhr.upload.onload = () => onProgress('running');
    xhr.onload = () => {
      if (xhr.status === 200) {
        resolve({ body: xhr.response, headers: (name) => xhr.getResponseHeader(name) });
        return;
      }
      const text = new TextDecoder().decode(xhr.response || new ArrayBuffer(0));
      const err = errorFrom(xhr.status, text, 'The request');
      err.retryAfter = Number(xhr.getResponseHeader('Retry-After')) || 0;
      if (err.status === 503 && err.code === 'timeout') err.retryAfter = 0;
      reject(err);
    };
    xhr.onerror = () => reject(new PageError('Cannot reach the server.', 'The connection failed; is depthkit serve still running?'));
    xhr.onabort = () => reject(new PageError('Cancelled.', 'A newer photo replaced this one.', 0, 'aborted'));
    xhr.send(file);
  });
}

// ---------------------------------------------------------------- .npy

/** A float32 .npy (format 1.0–3.0, C order) as { shape, data }. */
function parseNpy(buffer) {
  const bytes = new Uint8Array(buffer);
  const magic = [0x93, 0x4e, 0x55, 0x4d, 0x50, 0x59];
  if (bytes.length < 10 || magic.some((b, i) => bytes[i] !== b)) throw new Error('the answer is not a .npy file');
  const major = bytes[6];
  const view = new DataView(buffer);
  const headerLen = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder('latin1').decode(bytes.subarray(start, start + headerLen));
  const descr = /'descr':\s*'([^']+)'/.exec(header);
  const fortran = /'fortran_order':\s*(True|False)/.exec(header);
  const shape = /'shape':\s*\(([^)]*)\)/.exec(header);
  if (!descr || descr[1] !== '<f4') throw new Error(`unexpected .npy dtype ${descr && descr[1]}`);
  if (!fortran || fortran[1] !== 'False') throw new Error('unexpected Fortran-order .npy');
  const dims = shape[1].split(',').map((s) => s.trim()).filter(Boolean).map(Number);
  const offset = start + headerLen;
  const count = dims.reduce((a, b) => a * b, 1);
  if (offset + 4 * count > bytes.length) throw new Error('the .npy answer is truncated');
  // A copy: the data offset need not be a multiple of 4 in every writer.
  const data = new Float32Array(buffer.slice(offset, offset + 4 * count));
  return { shape: dims, data };
}

// ---------------------------------------------------------------- a photo

async function handleFile(file) {
  if (!file) return;
  hideError();
  if (state.request) state.request.abort();
  const generation = ++state.generation;
  state.file = file;
  state.stem = (file.name || 'photo').replace(/\.[^.]*$/, '') || 'photo';
  state.depth = null;
  setState('uploading');
  $('drop').hidden = true;
  $('result').hidden = false;
  setDownloadsEnabled(false);
  const photo = $('photo');
  if (photo.src) URL.revokeObjectURL(photo.src);
  photo.src = URL.createObjectURL(file);
  photo.onload = () => {
    if (!state.depth) setAspect(photo.naturalWidth, photo.naturalHeight);
  };
  $('photo-size').textContent = file.name ? `${file.name}` : '';
  clearDepthCanvas();
  $('meta').textContent = '';
  readoutHint();
  pending('Uploading…', 0);
  const started = performance.now();
  try {
    const answer = await postDepth(file, 'npy', (phase, v) => {
      if (generation !== state.generation) return;
      if (phase === 'upload') pending(`Uploading… ${Math.round(v * 100)} %`, v);
      if (phase === 'running') {
        setState('running');
        pending('Running the model…');
      }
      if (phase === 'retry') pending(`${v.title} ${v.message} Retrying in ${v.retryAfter} s…`);
    });
    if (generation !== state.generation) return;
    showDepth(answer, performance.now() - started);
  } catch (e) {
    if (generation !== state.generation || e.code === 'aborted') return;
    pending(null);
    // Back to the drop zone, with the server's message above it.
    $('result').hidden = true;
    $('drop').hidden = false;
    setState('error');
    showError(e);
  }
}

function showDepth(answer, elapsedMs) {
  const { shape, data } = parseNpy(answer.body);
  const [h, w] = shape;
  state.npy = answer.body;
  state.depth = data;
  state.width = w;
  state.height = h;
  state.kind = answer.headers('X-Depthkit-Kind') || 'relative';
  state.dataRange = finiteRange(data);
  state.robustRange = percentileRange(data, 0.02, 0.98);
  setAspect(w, h);
  $('photo-size').textContent = `${state.file.name ? `${state.file.name} · ` : ''}${w} × ${h}`;
  $('depth-caption').textContent = state.kind === 'metric' ? 'Depth (metres)' : 'Relative depth (larger = nearer)';
  applyRangeMode();
  pending(null);
  const timing = parseServerTiming(answer.headers('Server-Timing'));
  const parts = [`${answer.headers('X-Depthkit-Model') || 'model'}`, `${state.kind}`];
  if (timing.infer !== undefined) parts.push(`inference ${timing.infer.toFixed(0)} ms`);
  parts.push(`round trip ${elapsedMs.toFixed(0)} ms`);
  $('meta').textContent = parts.join(' · ');
  setDownloadsEnabled(true);
  setState('done');
  if (state.view === '3d') show3d();
}

function parseServerTiming(header) {
  const out = {};
  for (const part of (header || '').split(',')) {
    const m = /^\s*([\w-]+);dur=([\d.]+)/.exec(part);
    if (m) out[m[1]] = Number(m[2]);
  }
  return out;
}

function setAspect(w, h) {
  if (!w || !h) return;
  for (const id of ['photo-frame', 'depth-frame']) $(id).style.aspectRatio = `${w} / ${h}`;
}

// ---------------------------------------------------------------- ranges and colours

function finiteRange(data) {
  let lo = Infinity;
  let hi = -Infinity;
  for (let i = 0; i < data.length; i++) {
    const v = data[i];
    if (v < lo) lo = v;
    if (v > hi) hi = v;
  }
  return lo <= hi ? [lo, hi] : [0, 0];
}

/** The p-th and q-th quantiles of the finite values (over at most 250 000 samples). */
function percentileRange(data, p, q) {
  const step = Math.max(1, Math.floor(data.length / 250000));
  const sample = [];
  for (let i = 0; i < data.length; i += step) if (Number.isFinite(data[i])) sample.push(data[i]);
  if (!sample.length) return [0, 0];
  const sorted = Float32Array.from(sample).sort();
  const at = (f) => sorted[Math.min(sorted.length - 1, Math.max(0, Math.round(f * (sorted.length - 1))))];
  return [at(p), at(q)];
}

function applyRangeMode() {
  const mode = $('range-mode').value;
  if (mode === 'full') setRange(state.dataRange, true);
  else if (mode === 'robust') setRange(state.robustRange, true);
  else readCustomRange();
}

function setRange([lo, hi], fill) {
  state.range = [Math.fround(lo), Math.fround(hi)];
  if (fill) {
    $('range-min').value = roundForInput(lo);
    $('range-max').value = roundForInput(hi);
    $('range-min').classList.remove('invalid');
    $('range-max').classList.remove('invalid');
  }
  redraw();
}

function roundForInput(v) {
  return Number.isFinite(v) ? String(Number(v.toPrecision(6))) : '';
}

function readCustomRange() {
  const lo = Number($('range-min').value);
  const hi = Number($('range-max').value);
  const ok = $('range-min').value !== '' && $('range-max').value !== '' && Number.isFinite(lo) && Number.isFinite(hi) && lo < hi;
  $('range-min').classList.toggle('invalid', !ok);
  $('range-max').classList.toggle('invalid', !ok);
  if (ok) setRange([lo, hi], false);
}

for (const id of ['range-min', 'range-max']) {
  $(id).addEventListener('input', () => {
    $('range-mode').value = 'custom';
    readCustomRange();
  });
}
$('range-mode').addEventListener('change', applyRangeMode);
$('cmap').addEventListener('change', () => {
  state.cmap = $('cmap').value;
  redraw();
});

/**
 * The colour of each value, as the library's `viz::colorize` computes it (f32 arithmetic, row
 * int(t * 256) of the table, clamped; NaN black): the same pixels as `?output=color`.
 */
function colorIndex(v, lo, span) {
  const t = span > 0 ? Math.fround(Math.fround(v - lo) / span) : 0;
  const x = Math.fround(t * 256);
  return x <= 0 ? 0 : x >= 255 ? 255 : Math.floor(x);
}

function clearDepthCanvas() {
  const c = $('depth-canvas');
  c.getContext('2d').clearRect(0, 0, c.width, c.height);
}

function redraw() {
  if (!state.depth) return;
  const { width: w, height: h, depth } = state;
  const [lo, hi] = state.range;
  const span = Math.fround(hi - lo);
  const lut = state.colormaps[state.cmap];
  const canvas = $('depth-canvas');
  canvas.width = w;
  canvas.height = h;
  const ctx = canvas.getContext('2d');
  const img = ctx.createImageData(w, h);
  const px = img.data;
  for (let i = 0, j = 0; i < depth.length; i++, j += 4) {
    const v = depth[i];
    if (Number.isFinite(v)) {
      const k = 3 * colorIndex(v, lo, span);
      px[j] = lut[k];
      px[j + 1] = lut[k + 1];
      px[j + 2] = lut[k + 2];
    }
    px[j + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
  drawColorbar(lut);
  $('bar-lo').textContent = formatValue(lo);
  $('bar-hi').textContent = formatValue(hi);
  if (state.viewer && state.view === '3d') state.viewer.show(threeOptions());
}

function drawColorbar(lut) {
  const bar = $('colorbar');
  const ctx = bar.getContext('2d');
  const img = ctx.createImageData(256, 1);
  for (let i = 0; i < 256; i++) {
    img.data.set([lut[3 * i], lut[3 * i + 1], lut[3 * i + 2], 255], 4 * i);
  }
  ctx.putImageData(img, 0, 0);
}

function formatValue(v) {
  if (!Number.isFinite(v)) return String(v);
  const unit = state.kind === 'metric' ? ' m' : '';
  const a = Math.abs(v);
  const text = a !== 0 && (a < 1e-3 || a >= 1e5) ? v.toExponential(3) : Number(v.toPrecision(5)).toString();
  return text + unit;
}

// ---------------------------------------------------------------- hover

function readoutHint() {
  const r = $('readout');
  r.textContent = 'Hover over either image to read the depth at a pixel.';
  r.dataset.x = r.dataset.y = r.dataset.value = '';
}

function onHover(e) {
  if (!state.depth) return;
  const rect = e.currentTarget.getBoundingClientRect();
  const fx = (e.clientX - rect.left) / rect.width;
  const fy = (e.clientY - rect.top) / rect.height;
  if (fx < 0 || fy < 0 || fx >= 1 || fy >= 1) return;
  const x = Math.min(state.width - 1, Math.floor(fx * state.width));
  const y = Math.min(state.height - 1, Math.floor(fy * state.height));
  const v = state.depth[y * state.width + x];
  const r = $('readout');
  r.dataset.x = String(x);
  r.dataset.y = String(y);
  r.dataset.value = String(v);
  r.replaceChildren();
  const b = document.createElement('b');
  b.textContent = formatValue(v);
  r.append(`x ${x}, y ${y}: `, b, state.kind === 'metric' ? '' : ' (relative)');
  for (const frame of ['photo-frame', 'depth-frame']) {
    const cross = $(frame).querySelector('.cross');
    cross.hidden = false;
    cross.style.left = `${((x + 0.5) / state.width) * 100}%`;
    cross.style.top = `${((y + 0.5) / state.height) * 100}%`;
  }
}

for (const frame of ['photo-frame', 'depth-frame']) {
  $(frame).addEventListener('pointermove', onHover);
  $(frame).addEventListener('pointerleave', () => {
    for (const c of document.querySelectorAll('.cross')) c.hidden = true;
  });
}

// ---------------------------------------------------------------- downloads

function setDownloadsEnabled(on) {
  for (const id of ['dl-npy', 'dl-png16', 'dl-color']) $(id).disabled = !on;
}

function save(blob, name) {
  const a = document.createElement('a');
  a.href = URL.createObjectURL(blob);
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}

$('dl-npy').addEventListener('click', () => {
  if (state.npy) save(new Blob([state.npy], { type: 'application/x-npy' }), `${state.stem}.npy`);
});
$('dl-color').addEventListener('click', () => {
  $('depth-canvas').toBlob((b) => b && save(b, `${state.stem}_color.png`), 'image/png');
});
$('dl-png16').addEventListener('click', async () => {
  const button = $('dl-png16');
  if (!state.file) return;
  button.disabled = true;
  const label = button.textContent;
  button.textContent = 'Preparing…';
  try {
    const answer = await postDepth(state.file, 'png16', () => {});
    save(new Blob([answer.body], { type: 'image/png' }), `${state.stem}_16bit.png`);
  } catch (e) {
    if (e.code !== 'aborted') showError(e);
  } finally {
    button.textContent = label;
    button.disabled = false;
  }
});

// ---------------------------------------------------------------- 3-D

function threeOptions() {
  return {
    depth: state.depth,
    width: state.width,
    height: state.height,
    range: state.range,
    kind: state.kind,
    lut: state.colormaps[state.cmap],
    photo: $('photo'),
    mode: $('three-mode').value,
    colors: $('three-colors').value,
    relief: Number($('relief').value),
  };
}

async function show3d() {
  const message = $('viewer-message');
  if (!state.depth) return;
  try {
    if (!state.viewer) {
      message.hidden = false;
      message.textContent = 'Loading the 3-D view…';
      const { DepthViewer } = await import('/assets/viewer3d.js');
      state.viewer = new DepthViewer($('viewer-canvas'));
    }
    message.hidden = true;
    state.viewer.show(threeOptions());
  } catch (e) {
    message.hidden = false;
    message.textContent = `The 3-D view cannot start: ${e.message}`;
    $('viewer').dataset.error = e.message;
  }
}

function setView(view) {
  state.view = view;
  $('view-2d').classList.toggle('on', view === '2d');
  $('view-3d').classList.toggle('on', view === '3d');
  $('view-2d').setAttribute('aria-pressed', String(view === '2d'));
  $('view-3d').setAttribute('aria-pressed', String(view === '3d'));
  $('panels').hidden = view === '3d';
  $('viewer').hidden = view !== '3d';
  if (view === '3d') show3d();
  else if (state.viewer) state.viewer.pause();
}

$('view-2d').addEventListener('click', () => setView('2d'));
$('view-3d').addEventListener('click', () => setView('3d'));
for (const id of ['three-mode', 'three-colors', 'relief']) {
  $(id).addEventListener('input', () => state.viewer && state.view === '3d' && state.viewer.show(threeOptions()));
}
$('reset-view').addEventListener('click', () => state.viewer && state.viewer.resetView());

// ---------------------------------------------------------------- choosing and dropping

$('file').addEventListener('change', (e) => {
  handleFile(e.target.files[0]);
  e.target.value = '';
});
$('new-photo').addEventListener('click', () => $('file').click());
$('drop').addEventListener('keydown', (e) => {
  if (e.key === 'Enter' || e.key === ' ') {
    e.preventDefault();
    $('file').click();
  }
});
$('drop').addEventListener('click', (e) => {
  if (e.target.tagName !== 'LABEL' && e.target.tagName !== 'INPUT') $('file').click();
});

let dragDepth = 0;
window.addEventListener('dragenter', (e) => {
  if (![...(e.dataTransfer?.types || [])].includes('Files')) return;
  dragDepth++;
  document.body.classList.add('dragging');
});
window.addEventListener('dragleave', () => {
  dragDepth = Math.max(0, dragDepth - 1);
  if (!dragDepth) document.body.classList.remove('dragging');
});
window.addEventListener('dragover', (e) => e.preventDefault());
window.addEventListener('drop', (e) => {
  e.preventDefault();
  dragDepth = 0;
  document.body.classList.remove('dragging');
  const file = [...(e.dataTransfer?.files || [])][0];
  if (file) handleFile(file);
});
window.addEventListener('paste', (e) => {
  const item = [...(e.clipboardData?.items || [])].find((i) => i.kind === 'file');
  if (item) handleFile(item.getAsFile());
});

// ---------------------------------------------------------------- start

loadColormaps().catch((e) => showError(new PageError('The page could not load its colour maps.', e.message)));
loadModel();
