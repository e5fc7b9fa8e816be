// mapswarm dashboard: a client of the public REST API, nothing more.
'use strict';

const $ = (sel, root = document) => root.querySelector(sel);
const $$ = (sel, root = document) => [...root.querySelectorAll(sel)];

// Every server string reaches the page through here, as text: h('td', {}, name) makes a
// text node of name, whatever it holds. Props set DOM properties (`className`, `href`),
// `dataset` entries and listeners (`onclick`); children are nodes, strings or arrays.
function h(tag, props = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'dataset') Object.assign(el.dataset, v);
    else if (k.startsWith('on')) el.addEventListener(k.slice(2), v);
    else el[k] = v;
  }
  el.append(...children.flat(Infinity).filter(c => c !== null && c !== undefined && c !== false).map(c => c instanceof Node ? c : String(c)));
  return el;
}
const fill = (el, ...children) => { el.replaceChildren(...children.flat(Infinity)); return el; };
const options = names => names.map(n => h('option', { value: n }, n));
const state = { models: [], datasets: [], mission: null, steps: [], current: -1, playing: true, follow: true,
                selected: null, mapImg: null, source: null, classNames: [], timer: null };

// With `--token`, the server wants a bearer token on /api: asked for once, kept in this tab.
const TOKEN_KEY = 'mapswarm-token';
function authHeaders(extra = {}) {
  const token = sessionStorage.getItem(TOKEN_KEY);
  return token ? { ...extra, authorization: `Bearer ${token}` } : extra;
}

async function authFetch(path, opts = {}, retried = false) {
  const res = await fetch(path, { ...opts, headers: authHeaders(opts.headers || {}) });
  if (res.status === 401 && !retried) {
    const token = window.prompt('This mapswarm server needs its access token:');
    if (token) {
      sessionStorage.setItem(TOKEN_KEY, token.trim());
      return authFetch(path, opts, true);
    }
  }
  return res;
}

async function api(path, opts = {}) {
  const res = await authFetch(path, opts);
  const type = res.headers.get('content-type') || '';
  const body = type.includes('json') ? await res.json() : await res.text();
  if (!res.ok) {
    const err = new Error(body && body.error ? body.error.message : `HTTP ${res.status}`);
    err.code = body && body.error ? body.error.code : 'http'; err.status = res.status;
    throw err;
  }
  return body;
}

// Server-Sent Events over fetch (EventSource cannot send the token): calls on[event](data).
function streamEvents(path, on) {
  const abort = new AbortController();
  (async () => {
    try {
      const res = await authFetch(path, { signal: abort.signal });
      if (!res.ok || !res.body) { if (on.error) on.error(); return; }
      const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = '';
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value;
        let cut;
        while ((cut = buffer.indexOf('\n\n')) >= 0) {
          const block = buffer.slice(0, cut); buffer = buffer.slice(cut + 2);
          let event = 'message', data = '';
          for (const line of block.split('\n')) {
            if (line.startsWith('event:')) event = line.slice(6).trim();
            else if (line.startsWith('data:')) data += line.slice(5).replace(/^ /, '');
          }
          if (data && on[event]) on[event](data);
        }
      }
    } catch (e) { if (!abort.signal.aborted && on.error) on.error(); }
  })();
  return { close: () => abort.abort() };
}

// An image or a download that needs the token: fetched, then handed over as a blob URL.
async function blobUrl(path) {
  const res = await authFetch(path);
  if (!res.ok) throw new Error(`HTTP ${res.status}`);
  return URL.createObjectURL(await res.blob());
}
document.addEventListener('click', async ev => {
  const a = ev.target.closest('a[data-download]');
  if (!a) return;
  ev.preventDefault();
  const link = document.createElement('a');
  link.href = await blobUrl(a.dataset.download);
  link.download = a.dataset.filename || '';
  document.body.appendChild(link); link.click(); link.remove();
});

// The hosted Rerun viewer cannot send the token: with one, a viewer session (a cookie the
// server sets for an hour) is opened before the viewer is.
document.addEventListener('click', async ev => {
  const a = ev.target.closest('a[data-viewer]');
  if (!a || !sessionStorage.getItem(TOKEN_KEY)) return;
  ev.preventDefault();
  const opened = window.open('about:blank', '_blank');
  try { await api('/api/viewer-session', { method: 'POST' }); } catch (_) { /* the viewer says what it cannot read */ }
  if (opened) { opened.opener = null; opened.location = a.href; } else location.href = a.href;
});

function colour(i) {
  const h = (i * 137.508) % 360;
  return `hsl(${h}, 75%, 60%)`;
}

// ------------------------------------------------------------------ tabs
$$('nav button').forEach(b => b.addEventListener('click', () => showTab(b.dataset.tab)));
function showTab(name) {
  $$('nav button').forEach(b => b.classList.toggle('active', b.dataset.tab === name));
  $$('.tab').forEach(t => t.classList.toggle('active', t.id === `tab-${name}`));
  if (name === 'missions') loadMissions();
  if (name === 'evaluations') loadEvaluations();
  if (name === 'models') renderModels();
  if (name === 'training') loadTrainingPage();
}

// ------------------------------------------------------------------ start-up
async function init() {
  try {
    const h = await api('/api/health');
    $('#health').textContent = `${h.status} · ${h.models} models · ${h.workers} workers`;
    state.liveProxy = h.rerun_proxy || null;
  } catch (e) { $('#health').textContent = 'server unreachable'; }
  await refreshCatalogue();
  // Asked for the token just now: health names the live proxy to a token holder only.
  if (!state.liveProxy && sessionStorage.getItem(TOKEN_KEY)) {
    try { state.liveProxy = (await api('/api/health')).rerun_proxy || null; } catch (_) { /* shown above */ }
  }
  $('#mission-form [name=model]').addEventListener('change', applyModelDefaults);
  applyModelDefaults();
  const id = new URLSearchParams(location.search).get('mission');
  if (id) openMission(id);
}

// The models and datasets the forms offer; again after an upload or a finished training.
async function refreshCatalogue(select) {
  state.models = await api('/api/models');
  state.datasets = await api('/api/datasets');
  const teams = state.models.filter(m => m.kind === 'team');
  for (const sel of [$('#mission-form [name=model]'), $('#eval-form [name=model]')]) {
    const keep = select || sel.value;
    fill(sel, options(teams.map(m => m.name)));
    if (teams.some(m => m.name === keep)) sel.value = keep;
    else if (teams.some(m => m.name === 'mnist-star4')) sel.value = 'mnist-star4';
  }
  const names = state.datasets.map(d => d.name);
  fill($('#mission-form [name=dataset]'), options(names));
  const train = $('#train-form [name=dataset]'), keep = train.value;
  fill(train, options(names));
  if (state.datasets.some(d => d.name === keep)) train.value = keep;
}

function applyModelDefaults() {
  const m = state.models.find(m => m.name === $('#mission-form [name=model]').value);
  if (!m) return;
  const f = $('#mission-form');
  f.delta.value = m.delta; f.delta.max = m.delta;
  f.horizon.value = m.horizon; f.range.value = m.range; f.speed.value = m.speed;
  f.dataset.value = m.dataset;
}

// ------------------------------------------------------------------ field errors
function clearErrors(form) {
  $$('.field-error', form).forEach(e => e.remove());
  $$('.invalid', form).forEach(e => e.classList.remove('invalid'));
  $('.error', form).textContent = '';
}
function showError(form, err) {
  const m = /^([a-z_]+)(\[\d+\])?(\.[a-z_]+)?: (.*)$/.exec(err.message || '');
  const input = m && $(`[data-field="${m[1]}"]`, form);
  if (input) {
    input.classList.add('invalid');
    const note = document.createElement('span');
    note.className = 'field-error'; note.textContent = m[4];
    input.closest('label').appendChild(note);
  } else {
    $('.error', form).textContent = err.message;
  }
}

function num(v) { return v === '' || v === undefined ? undefined : Number(v); }

// ------------------------------------------------------------------ start a mission
$('#mission-form').addEventListener('submit', async ev => {
  ev.preventDefault();
  const f = ev.target;
  clearErrors(f);
  const body = { model: f.model.value, dataset: f.dataset.value, split: f.split.value,
                 robots: num(f.robots.value), delta: num(f.delta.value), horizon: num(f.horizon.value),
                 range: num(f.range.value), speed: num(f.speed.value), seed: num(f.seed.value), policy: f.policy.value };
  try {
    if (f.upload.files.length) {
      const up = await api('/api/maps', { method: 'POST', body: f.upload.files[0],
                                          headers: { 'content-type': f.upload.files[0].type || 'application/octet-stream' } });
      body.map_id = up.id;
    } else if (!f.random.checked) {
      body.index = num(f.index.value);
    }
    const text = f.removals.value.trim();
    if (text) {
      body.removals = text.split(',').map(p => {
        const [step, count] = p.split(':').map(Number);
        if (!Number.isInteger(step) || !Number.isInteger(count)) throw Object.assign(new Error('removals: write step:count, e.g. 6:4'), {});
        return { step, count };
      });
    }
    for (const k of Object.keys(body)) if (body[k] === undefined || Number.isNaN(body[k])) delete body[k];
    const res = await api('/api/missions', { method: 'POST', headers: { 'content-type': 'application/json' }, body: JSON.stringify(body) });
    openMission(res.id);
  } catch (e) { showError(f, e); }
});

// ------------------------------------------------------------------ mission view
async function openMission(id) {
  showTab('mission');
  if (state.source) state.source.close();
  clearInterval(state.timer);
  state.steps = []; state.current = -1; state.selected = null; state.follow = true; state.playing = true;
  $('#play').textContent = 'Pause';
  const m = await api(`/api/missions/${id}`);
  state.mission = m;
  showMissionLinks(m);
  state.classNames = m.spec.class_names || [];
  $('#mission-title').textContent = `Mission ${id} · ${m.spec.model} · ${m.spec.map_id ? 'uploaded map' : `${m.spec.dataset} ${m.spec.split} #${m.spec.index}`}`;
  setStatus(m.status);
  const img = new Image();
  img.onload = () => { state.mapImg = img; sizeCanvas(); draw(); };
  blobUrl(m.map_url).then(url => { img.src = url; }).catch(() => {});
  history.replaceState(null, '', `?mission=${id}`);
  const src = streamEvents(m.events_url, {
    step: data => {
      state.steps.push(JSON.parse(data));
      $('#scrubber').max = state.steps.length - 1;
      if (state.follow) { state.current = state.steps.length - 1; $('#scrubber').value = state.current; draw(); }
    },
    end: async data => {
      src.close();
      const end = JSON.parse(data);
      setStatus(end.status);
      state.mission = await api(`/api/missions/${id}`);
      showMissionLinks(state.mission);
      state.follow = false;
      draw();
      if (state.playing && state.steps.length) startReplay();
    },
  });
  state.source = src;
}

function setStatus(s) { $('#mission-status').textContent = s; }

// The Rerun web viewer this server hosts, opening a mission's recording.
function viewerUrl(m) { return `/viewer/?url=${encodeURIComponent(location.origin + m.recording_url)}`; }

function showMissionLinks(m) {
  const done = m.status !== 'queued' && m.status !== 'running';
  // The live proxy (its URL is given only to a caller who may read it; with a token, the
  // page asks for health again once it has the token).
  $('#mission-live').hidden = done || !state.liveProxy;
  if (state.liveProxy) $('#mission-live-rerun').href = `/viewer/?url=${encodeURIComponent(state.liveProxy)}`;
  $('#mission-links').hidden = !done;
  if (!done) return;
  const rrd = $('#mission-rrd');
  rrd.href = m.recording_url; rrd.dataset.download = m.recording_url; rrd.dataset.filename = `${m.id}.rrd`;
  $('#mission-rerun').href = viewerUrl(m);
}

function sizeCanvas() {
  const c = $('#map-canvas');
  const [w, h] = state.mission.spec.map_size;
  const scale = Math.min(640 / w, 480 / h);
  c.width = Math.round(w * scale); c.height = Math.round(h * scale);
  state.scale = scale;
}

function startReplay() {
  clearInterval(state.timer);
  state.current = 0;
  state.timer = setInterval(() => {
    if (!state.playing) return;
    if (state.current >= state.steps.length - 1) { clearInterval(state.timer); return; }
    state.current += 1; $('#scrubber').value = state.current; draw();
  }, 400);
}

$('#play').addEventListener('click', () => {
  state.playing = !state.playing;
  $('#play').textContent = state.playing ? 'Pause' : 'Play';
  if (state.playing && !state.follow && state.current >= state.steps.length - 1) startReplay();
  else if (state.playing && !state.follow && !state.timer) startReplay();
});
$('#scrubber').addEventListener('input', e => {
  state.follow = false; state.current = Number(e.target.value); draw();
});
$('#map-canvas').addEventListener('click', e => {
  const step = state.steps[state.current];
  if (!step) return;
  const r = e.target.getBoundingClientRect();
  const x = (e.clientX - r.left) * (e.target.width / r.width) / state.scale;
  const y = (e.clientY - r.top) * (e.target.height / r.height) / state.scale;
  let best = null, bestD = Infinity;
  step.positions.forEach((p, i) => {
    if (!step.active[i]) return;
    const d = Math.hypot(p[0] - x, p[1] - y);
    if (d < bestD) { bestD = d; best = i; }
  });
  state.selected = bestD <= Math.max(step.view, 12 / state.scale) ? best : null;
  draw();
});

function star(ctx, x, y, r) {
  ctx.beginPath();
  for (let k = 0; k < 10; k++) {
    const a = -Math.PI / 2 + k * Math.PI / 5, rr = k % 2 ? r * 0.45 : r;
    ctx.lineTo(x + rr * Math.cos(a), y + rr * Math.sin(a));
  }
  ctx.closePath();
}

function draw() {
  const c = $('#map-canvas'), ctx = c.getContext('2d');
  const s = state.scale || 1;
  ctx.clearRect(0, 0, c.width, c.height);
  if (state.mapImg) { ctx.imageSmoothingEnabled = false; ctx.drawImage(state.mapImg, 0, 0, c.width, c.height); }
  const step = state.steps[state.current];
  if (!step) { c.dataset.robotsDrawn = '0'; return; }
  $('#step-counter').textContent = `step ${step.t + 1} / ${state.mission.spec.settings.horizon}`;
  const n = step.positions.length;
  const px = p => [p[0] * s, p[1] * s];
  // trails
  for (let i = 0; i < n; i++) {
    if (!step.active[i]) continue;
    ctx.strokeStyle = colour(i); ctx.globalAlpha = 0.55; ctx.lineWidth = 1.5; ctx.beginPath();
    for (let t = 0; t <= state.current; t++) { const [x, y] = px(state.steps[t].positions[i]); t ? ctx.lineTo(x, y) : ctx.moveTo(x, y); }
    ctx.stroke();
  }
  ctx.globalAlpha = 1;
  // links (dashed), the selected robot's star on top
  ctx.setLineDash([5, 4]); ctx.lineWidth = 1; ctx.strokeStyle = 'rgba(255,255,255,0.7)';
  for (const [from, to] of step.links) {
    const [x1, y1] = px(step.positions[from]), [x2, y2] = px(step.positions[to]);
    ctx.beginPath(); ctx.moveTo(x1, y1); ctx.lineTo(x2, y2); ctx.stroke();
  }
  if (state.selected !== null) {
    ctx.setLineDash([]); ctx.lineWidth = 3; ctx.strokeStyle = colour(state.selected);
    for (const j of step.stars[state.selected]) {
      const [x1, y1] = px(step.positions[j]), [x2, y2] = px(step.positions[state.selected]);
      ctx.beginPath(); ctx.moveTo(x1, y1); ctx.lineTo(x2, y2); ctx.stroke();
    }
  }
  ctx.setLineDash([]);
  // footprints, robots, goals
  let drawn = 0;
  const half = step.view * s / 2;
  for (let i = 0; i < n; i++) {
    if (!step.active[i]) continue;
    const [x, y] = px(step.positions[i]);
    ctx.strokeStyle = colour(i); ctx.lineWidth = i === state.selected ? 3 : 1.5;
    ctx.fillStyle = colour(i); ctx.globalAlpha = 0.25;
    ctx.fillRect(x - half, y - half, 2 * half, 2 * half);
    ctx.globalAlpha = 1;
    ctx.strokeRect(x - half, y - half, 2 * half, 2 * half);
    const [gx, gy] = px(step.goals[i]);
    star(ctx, gx, gy, Math.max(4, half * 0.6)); ctx.fill();
    drawn++;
  }
  c.dataset.robotsDrawn = String(drawn);
  drawBeliefs(step);
}

function bars(el, q) {
  const top = q.indexOf(Math.max(...q));
  fill(el, q.map((v, k) => {
    const bar = h('span', { className: 'fill', dataset: { width: (100 * v).toFixed(1) } });
    // Widths through the CSSOM: the page's CSP allows no inline style attributes.
    bar.style.width = `${bar.dataset.width}%`;
    return h('div', { className: k === top ? 'bar top' : 'bar' },
      h('span', { className: 'label' }, state.classNames[k] ?? k), h('span', { className: 'track' }, bar),
      h('span', {}, `${(100 * v).toFixed(0)}%`));
  }));
}

function drawBeliefs(step) {
  const live = step.beliefs.filter((q, i) => step.active[i] && q.length);
  if (!live.length) return;
  const k = live[0].length;
  const team = Array.from({ length: k }, (_, c) => live.reduce((a, q) => a + q[c], 0) / live.length);
  bars($('#team-bars'), team);
  const pred = team.indexOf(Math.max(...team));
  $('#team-prediction').textContent = state.classNames[pred] ?? pred;
  const spec = state.mission.spec;
  const result = state.mission.result;
  const truth = result ? result.truth : null;
  $('#team-truth').textContent = truth === null || truth === undefined ? (spec.map_id ? 'unknown (upload)' : '…') : (state.classNames[truth] ?? truth);
  const v = $('#team-verdict');
  if (truth === null || truth === undefined) { v.textContent = `step ${step.t + 1}`; v.className = 'verdict'; }
  else { v.textContent = pred === truth ? 'correct' : 'wrong'; v.className = `verdict ${pred === truth ? 'ok' : 'bad'}`; }
  const i = state.selected;
  if (i !== null && step.beliefs[i] && step.beliefs[i].length) {
    $('#robot-title').textContent = `Robot ${i}`;
    $('#robot-star').textContent = `star S${step.stars[i].length}: hears ${step.stars[i].length ? step.stars[i].map(j => 'r' + j).join(', ') : 'nobody'}`;
    bars($('#robot-bars'), step.beliefs[i]);
  } else {
    $('#robot-title').textContent = 'Robot –'; $('#robot-star').textContent = 'click a robot'; fill($('#robot-bars'));
  }
}

// ------------------------------------------------------------------ missions list
async function loadMissions() {
  const list = await api('/api/missions?limit=50');
  fill($('#missions-table tbody'), list.map(m => {
    const r = m.result;
    const res = r ? `${r.prediction_name}${r.truth_name !== null && r.truth_name !== undefined ? ` / ${r.truth_name} ${r.correct ? '✓' : '✗'}` : ''}` : '';
    const url = `${location.origin}${m.recording_url}`;
    const map = m.spec.map_id ? 'upload' : `${m.spec.dataset} #${m.spec.index}`;
    const rec = m.status === 'done' || m.status === 'cancelled' ? [
      h('a', { href: m.recording_url, dataset: { download: m.recording_url, filename: `${m.id}.rrd` } }, '.rrd'), ' ',
      h('a', { href: viewerUrl(m), target: '_blank', rel: 'noopener', dataset: { viewer: '' } }, 'Open in Rerun'), ' ',
      h('code', {}, `rerun ${url}`)] : [];
    return h('tr', {}, h('td', {}, m.id), h('td', {}, m.spec.model), h('td', {}, map), h('td', {}, m.spec.settings.robots),
      h('td', {}, m.status), h('td', {}, res), h('td', {}, rec),
      h('td', {}, h('button', { onclick: () => openMission(m.id) }, 'open')));
  }));
}

// ------------------------------------------------------------------ evaluations
$('#eval-form [name=experiment]').addEventListener('change', e => {
  const f = $('#eval-form');
  f.robots.value = { accuracy: '1,5,10', scale: '5,10,20,40,80', removal: '20', horizon: '1,5,10' }[e.target.value];
  f.horizon.value = e.target.value === 'horizon' ? 30 : (e.target.value === 'removal' ? 10 : '');
});
$('#eval-form').addEventListener('submit', async ev => {
  ev.preventDefault();
  const f = ev.target;
  clearErrors(f);
  const body = { model: f.model.value, experiment: f.experiment.value,
                 robots: f.robots.value.split(',').filter(x => x.trim()).map(Number),
                 horizon: num(f.horizon.value), seeds: num(f.seeds.value), samples: num(f.samples.value) };
  for (const k of Object.keys(body)) if (body[k] === undefined) delete body[k];
  try {
    const res = await api('/api/evaluations', { method: 'POST', headers: { 'content-type': 'application/json' }, body: JSON.stringify(body) });
    await loadEvaluations();
    watchEvaluation(res.id);
  } catch (e) { showError(f, e); }
});

async function loadEvaluations() {
  const list = await api('/api/evaluations?limit=30');
  fill($('#evals-table tbody'), list.map(e => jobRow(e, [e.spec.request.experiment, e.spec.model], () => watchEvaluation(e.id))));
  loadTrainingTime();
}

// A row of a job table: id, what it is, progress, status (and error), an open button.
function jobRow(job, what, open) {
  return h('tr', { dataset: { id: job.id } }, h('td', {}, job.id), what.map(v => h('td', {}, v)),
    h('td', {}, h('progress', { max: 1, value: job.progress })), h('td', {}, job.status + (job.error ? `: ${job.error}` : '')),
    h('td', {}, h('button', { onclick: open }, 'open')));
}

function table(columns, rows) {
  return h('table', {}, h('thead', {}, h('tr', {}, columns.map(c => h('th', {}, c)))), h('tbody', {}, rows));
}

// Table III: each Complete-⟨N⟩ run's validation accuracy against its training minutes, and
// when (if ever, within its cap) it reached Star-⟨5⟩'s accuracy at N.
async function loadTrainingTime() {
  let r;
  try { r = await api('/api/reports/training-time'); } catch (_) { $('#training-time-panel').hidden = true; return; }
  $('#training-time-panel').hidden = false;
  const series = {};
  for (const row of r.rows) series[`Complete-⟨${row.robots}⟩`] = row.curve.map(([s, a]) => [Math.round(s / 6) / 10, a]);
  const lowest = Math.min(...r.rows.map(x => x.target));
  plot($('#training-time-plot'), series, ['training minutes', 'validation accuracy % at N'], { label: `Star-⟨5⟩ target ≥ ${lowest.toFixed(2)}%`, y: lowest }, {});
  const min = s => (s / 60).toFixed(1);
  const time = x => x.seconds_to_target !== null && x.seconds_to_target !== undefined
    ? `${min(x.seconds_to_target)} min` : `> ${min(x.cap_seconds || x.seconds_trained)} min (cap)`;
  fill($('#training-time-table'),
    table(['robots N', 'Star-⟨5⟩ target', 'best reached', 'training time to target'],
      r.rows.map(x => h('tr', { dataset: { robots: x.robots } }, h('td', {}, x.robots), h('td', {}, `${x.target.toFixed(2)}%`),
        h('td', {}, `${x.best_validation.toFixed(2)}%`), h('td', {}, time(x))))),
    h('p', { className: 'muted' }, `${r.validation} · ${r.star_model} itself trained ${min(r.star_training_seconds)} min`));
}

async function watchEvaluation(id) {
  clearInterval(state.evalTimer);
  const tick = async () => {
    const e = await api(`/api/evaluations/${id}`);
    const row = $(`#evals-table tr[data-id="${id}"]`);
    if (row) { $('progress', row).value = e.progress; row.children[4].textContent = e.status; }
    $('#report-title').textContent = `Report ${id} · ${e.spec.request.experiment} · ${e.status} (${Math.round(100 * e.progress)}%)`;
    if (e.status !== 'queued' && e.status !== 'running') {
      clearInterval(state.evalTimer);
      if (e.report) renderReport(e);
    }
  };
  await tick();
  state.evalTimer = setInterval(tick, 700);
}

function renderReport(e) {
  const r = e.report;
  const exp = r.experiment;
  let series = {};
  const xKey = exp === 'removal' ? 'removed' : 'robots';
  const yKey = exp === 'horizon' ? 'horizon_needed' : 'accuracy';
  const hearingLabel = { all_others: ' (hears all)', first_slots: ' (first N−1)' };
  for (const row of r.rows) {
    const name = row.model + (hearingLabel[row.hearing] || '');
    (series[name] = series[name] || []).push([row[xKey], row[yKey]]);
  }
  const labels = { accuracy: ['robots N', 'accuracy %'], scale: ['robots N', 'accuracy %'], removal: ['robots removed', 'accuracy %'], horizon: ['robots N', 'horizon T needed'] }[exp];
  const extra = exp === 'horizon' ? { 'N·T': r.rows.filter(x => x.robot_steps_needed).map(x => [x.robots, x.robot_steps_needed]) } : {};
  plot($('#plot'), series, labels, r.centralized ? { label: `${r.centralized.model} (full image)`, y: r.centralized.accuracy } : null, extra);
  const cols = ['model', 'hearing', 'robots', 'horizon', 'removed', 'accuracy', 'std', 'team_accuracy', 'horizon_needed', 'robot_steps_needed'];
  const fmt = v => typeof v === 'number' && !Number.isInteger(v) ? v.toFixed(2) : (v ?? '');
  const rows = r.rows.map(row => h('tr', {}, cols.map(c => h('td', {}, fmt(row[c])))));
  if (r.centralized) {
    rows.push(h('tr', {}, [r.centralized.model, '', 'full image', '', '', r.centralized.accuracy.toFixed(2)].map(v => h('td', {}, v))));
  }
  fill($('#report-table'), table(cols, rows),
    h('p', { className: 'muted' }, `${r.samples} ${r.dataset} ${r.split} maps · seeds ${r.seeds.join(', ')} · view ${r.observation_percent.toFixed(2)}% of the map · δ=${r.delta} · ${Math.round(r.robot_steps_per_s)} robot-steps/s`));
  const a = $('#report-csv'); a.href = e.csv_url; a.dataset.download = e.csv_url; a.dataset.filename = `${e.id}.csv`; a.hidden = false;
}

// About eight round values (1, 2 or 5 × 10^k apart) between x0 and x1, for a dense axis.
function roundTicks(x0, x1) {
  const raw = (x1 - x0) / 8, mag = 10 ** Math.floor(Math.log10(raw || 1));
  const step = [1, 2, 5, 10].map(m => m * mag).find(s => s >= raw) || 10 * mag;
  const out = [];
  for (let x = Math.ceil(x0 / step) * step; x <= x1 + 1e-9; x += step) out.push(Number(x.toFixed(6)));
  return out;
}

function plot(canvas, series, [xl, yl], hline, extra) {
  const ctx = canvas.getContext('2d');
  const W = canvas.width, H = canvas.height, L = 60, R = 160, T = 20, B = 45;
  ctx.clearRect(0, 0, W, H);
  const all = Object.values(series).flat().concat(Object.values(extra).flat()).filter(p => p[1] !== null && p[1] !== undefined);
  if (hline) all.push([all.length ? all[0][0] : 0, hline.y]);
  if (!all.length) { canvas.dataset.pointsDrawn = '0'; return; }
  const xs = all.map(p => p[0]), ys = all.map(p => p[1]);
  let x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (x0 === x1) { x0 -= 1; x1 += 1; }
  const pad = (y1 - y0) * 0.1 || 1; y0 -= pad; y1 += pad;
  const X = x => L + (x - x0) / (x1 - x0) * (W - L - R), Y = y => H - B - (y - y0) / (y1 - y0) * (H - T - B);
  ctx.strokeStyle = '#8b98a5'; ctx.fillStyle = '#8b98a5'; ctx.font = '12px sans-serif'; ctx.lineWidth = 1;
  ctx.beginPath(); ctx.moveTo(L, T); ctx.lineTo(L, H - B); ctx.lineTo(W - R, H - B); ctx.stroke();
  for (let k = 0; k <= 4; k++) {
    const y = y0 + (y1 - y0) * k / 4; ctx.fillText(y.toFixed(1), 8, Y(y) + 4);
    ctx.globalAlpha = 0.15; ctx.beginPath(); ctx.moveTo(L, Y(y)); ctx.lineTo(W - R, Y(y)); ctx.stroke(); ctx.globalAlpha = 1;
  }
  // Many x values (a loss curve per batch): label only the whole ones.
  const ticks = [...new Set(xs)];
  (ticks.length > 12 ? roundTicks(x0, x1) : ticks).forEach(x => ctx.fillText(String(x), X(x) - 6, H - B + 16));
  ctx.fillText(xl, (W - R) / 2, H - 8);
  ctx.save(); ctx.translate(14, H / 2 + 30); ctx.rotate(-Math.PI / 2); ctx.fillText(yl, 0, 0); ctx.restore();
  let points = 0, k = 0;
  const draw = (name, pts, dashed) => {
    const c = colour(k++);
    ctx.strokeStyle = c; ctx.fillStyle = c; ctx.lineWidth = 2; ctx.setLineDash(dashed ? [6, 4] : []);
    ctx.beginPath();
    pts.filter(p => p[1] !== null && p[1] !== undefined).forEach((p, i) => i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1])));
    ctx.stroke(); ctx.setLineDash([]);
    for (const p of pts) if (p[1] !== null && p[1] !== undefined) { ctx.beginPath(); ctx.arc(X(p[0]), Y(p[1]), 4, 0, 7); ctx.fill(); points++; }
    ctx.fillText(name, W - R + 10, T + 16 * k);
  };
  for (const [name, pts] of Object.entries(series)) draw(name, pts, false);
  for (const [name, pts] of Object.entries(extra)) draw(name, pts, true);
  if (hline) {
    ctx.strokeStyle = '#3fb950'; ctx.setLineDash([3, 3]); ctx.beginPath(); ctx.moveTo(L, Y(hline.y)); ctx.lineTo(W - R, Y(hline.y)); ctx.stroke();
    ctx.setLineDash([]); ctx.fillStyle = '#3fb950'; ctx.fillText(hline.label, W - R + 10, T + 16 * (++k));
  }
  canvas.dataset.pointsDrawn = String(points);
}

// ------------------------------------------------------------------ models
function renderModels() {
  fill($('#models-table tbody'), state.models.map(m => {
    const test = m.test_accuracy && m.test_accuracy.rows ? m.test_accuracy.rows.map(r => `N=${r.robots}: ${r.accuracy.toFixed(2)}%`).join(', ') : '';
    return h('tr', {}, [m.name, m.fusion, m.dataset, m.delta, m.robots, m.horizon,
      `${m.obs}px (${m.observation_percent.toFixed(2)}%)`, m.range, m.speed,
      m.validation_accuracy !== null ? `${m.validation_accuracy.toFixed(2)}%` : '', test].map(v => h('td', {}, v)));
  }));
}

// ------------------------------------------------------------------ training
const training = { file: null, id: null, source: null, timer: null, batches: [], epochs: [] };

function chooseDataset(file) {
  training.file = file;
  const zone = $('#drop-zone');
  zone.classList.toggle('chosen', !!file);
  if (file) fill(zone, h('strong', {}, file.name), ` · ${(file.size / 1024).toFixed(0)} KiB`);
  const name = $('#dataset-name');
  if (file && !name.value) name.value = file.name.replace(/\.zip$/i, '').toLowerCase().replace(/[^a-z0-9-]+/g, '-').replace(/^-+/, '').slice(0, 48);
}
const zone = $('#drop-zone');
zone.addEventListener('dragover', ev => { ev.preventDefault(); zone.classList.add('over'); });
zone.addEventListener('dragleave', () => zone.classList.remove('over'));
zone.addEventListener('drop', ev => {
  ev.preventDefault(); zone.classList.remove('over');
  if (ev.dataTransfer.files.length) chooseDataset(ev.dataTransfer.files[0]);
});
$('#dataset-file').addEventListener('change', ev => chooseDataset(ev.target.files[0]));

$('#upload-dataset').addEventListener('click', async () => {
  const panel = $('#dataset-panel');
  clearErrors(panel);
  if (!training.file) { $('#dataset-error').textContent = 'Drop or choose a .zip first.'; return; }
  const name = $('#dataset-name').value.trim();
  try {
    const up = await api(`/api/datasets?name=${encodeURIComponent(name)}`,
                         { method: 'POST', headers: { 'content-type': 'application/zip' }, body: training.file });
    $('#dataset-error').textContent = '';
    await refreshCatalogue();
    $('#train-form [name=dataset]').value = up.name;
    renderDatasets();
  } catch (e) {
    // The upload's checks answer on `dataset` (the zip) or `name`.
    if (/^dataset: /.test(e.message)) $('#dataset-error').textContent = e.message.replace(/^dataset: /, '');
    else showError(panel, e);
  }
});

function renderDatasets() {
  const remove = async d => {
    try { await api(`/api/datasets/${encodeURIComponent(d.name)}`, { method: 'DELETE' }); } catch (e) { $('#dataset-error').textContent = e.message; }
    await refreshCatalogue(); renderDatasets();
  };
  fill($('#datasets-table tbody'), state.datasets.map(d => {
    const img = h('img', { alt: '' });
    blobUrl(d.preview_url).then(u => { img.src = u; }).catch(() => {});
    const uploaded = d.origin === 'uploaded';
    return h('tr', { dataset: { name: d.name } }, h('td', {}, img),
      h('td', {}, d.name, uploaded ? [' ', h('span', { className: 'badge' }, 'uploaded')] : []),
      h('td', {}, `${d.classes.length}: ${d.classes.slice(0, 6).join(', ')}${d.classes.length > 6 ? ', …' : ''}`),
      h('td', {}, `${d.train} / ${d.test}`), h('td', {}, `${d.map_size[0]}×${d.map_size[1]}`),
      h('td', {}, uploaded ? h('button', { onclick: () => remove(d) }, 'delete') : []));
  }));
}

$('#train-form').addEventListener('submit', async ev => {
  ev.preventDefault();
  const f = ev.target;
  clearErrors(f);
  const body = { dataset: f.dataset.value, name: f.name.value.trim() || undefined, central: f.central.checked,
                 fusion: f.fusion.value, robots: num(f.robots.value), delta: num(f.delta.value), horizon: num(f.horizon.value),
                 obs: num(f.obs.value), epochs: num(f.epochs.value), phase1: num(f.phase1.value), batch: num(f.batch.value),
                 lr: num(f.lr.value), seed: num(f.seed.value) };
  for (const k of Object.keys(body)) if (body[k] === undefined || Number.isNaN(body[k])) delete body[k];
  try {
    const res = await api('/api/trainings', { method: 'POST', headers: { 'content-type': 'application/json' }, body: JSON.stringify(body) });
    await loadTrainings();
    openTraining(res.id);
  } catch (e) { showError(f, e); }
});

async function loadTrainingPage() {
  await refreshCatalogue();
  renderDatasets();
  await loadTrainings();
}

async function loadTrainings() {
  const list = await api('/api/trainings?limit=30');
  fill($('#trainings-table tbody'), list.map(t => jobRow(t, [t.spec.name, t.spec.dataset], () => openTraining(t.id))));
}

function drawTrainingCurves() {
  const loss = training.batches.map(b => [b.epoch - 1 + b.batch / b.batches, b.loss]);
  plot($('#training-loss'), { 'training loss': loss }, ['epoch', 'loss'], null, {});
  const acc = {
    'train accuracy': training.epochs.map(e => [e.epoch, e.train_accuracy]),
    'validation accuracy': training.epochs.map(e => [e.epoch, e.validation_accuracy]),
  };
  plot($('#training-accuracy'), acc, ['epoch', 'accuracy %'], null, {});
}

async function openTraining(id) {
  if (training.source) training.source.close();
  clearInterval(training.timer);
  Object.assign(training, { id, batches: [], epochs: [] });
  const t = await api(`/api/trainings/${id}`);
  $('#training-title').textContent = `Training ${id} · ${t.spec.name} on ${t.spec.dataset}`;
  $('#training-actions').hidden = true;
  drawTrainingCurves();
  training.source = streamEvents(t.events_url, {
    progress: data => {
      const p = JSON.parse(data);
      if (p.kind === 'batch') training.batches.push(p);
      if (p.kind === 'epoch') {
        // A resumed run repeats the epoch it was stopped in: keep the finished one.
        training.epochs = training.epochs.filter(e => e.epoch !== p.epoch).concat([p]);
      }
      drawTrainingCurves();
    },
    end: data => { showTrainingEnd(JSON.parse(data), t); },
  });
  const tick = async () => {
    const now = await api(`/api/trainings/${id}`);
    $('#training-status').textContent = `${now.status} · ${Math.round(100 * now.progress)}%`;
    const row = $(`#trainings-table tr[data-id="${id}"]`);
    if (row) { $('progress', row).value = now.progress; row.children[4].textContent = now.status; }
    const running = now.status === 'queued' || now.status === 'running';
    $('#training-cancel').hidden = !running;
    if (running) $('#training-actions').hidden = false;
    else clearInterval(training.timer);
  };
  await tick();
  training.timer = setInterval(tick, 700);
}

async function showTrainingEnd(end, t) {
  $('#training-status').textContent = end.status;
  const done = end.status === 'done' && end.result;
  $('#training-summary').textContent = done
    ? `Model ${end.result.model}: validation accuracy ${end.result.validation_accuracy.toFixed(2)}% after ${end.result.epochs} epochs, ${end.result.wall_seconds.toFixed(1)} s.`
    : `Ended ${end.status}${end.error ? ': ' + end.error : ''}.`;
  $('#training-actions').hidden = !done;
  $('#training-mission').hidden = !done || t.spec.central;
  $('#training-eval').hidden = !done || t.spec.central;
  $('#training-cancel').hidden = true;
  if (done) await refreshCatalogue(end.result.model);
  loadTrainings();
}

$('#training-cancel').addEventListener('click', async () => {
  if (training.id) await api(`/api/trainings/${training.id}/cancel`, { method: 'POST' });
});

$('#training-mission').addEventListener('click', async () => {
  const t = await api(`/api/trainings/${training.id}`);
  const res = await api('/api/missions', { method: 'POST', headers: { 'content-type': 'application/json' },
                                           body: JSON.stringify({ model: t.result.model, index: 0 }) });
  await refreshCatalogue(t.result.model);
  applyModelDefaults();
  openMission(res.id);
});

$('#training-eval').addEventListener('click', async () => {
  const t = await api(`/api/trainings/${training.id}`);
  const robots = [...new Set([1, t.spec.robots])];
  const res = await api('/api/evaluations', { method: 'POST', headers: { 'content-type': 'application/json' },
                                              body: JSON.stringify({ model: t.result.model, robots, seeds: 1 }) });
  await refreshCatalogue(t.result.model);
  showTab('evaluations');
  watchEvaluation(res.id);
});

init();
