// The Mission page: start a mission, watch it live or replay it on the map — views, trails,
// links after the δ cap (lost ones faded and crossed) and goals, each a layer the user
// switches; zoom with the wheel, pan
// by dragging, double-click to see the whole map — and read the team's and a robot's belief.

import { $, h, fill, num, colour, clearErrors, showError } from './dom.js';
import { api, blobUrl, postJson, streamEvents } from './api.js';
import { catalogue } from './catalogue.js';
import { showTab } from './tabs.js';

const state = { mission: null, steps: [], current: -1, playing: true, follow: true, selected: null,
                mapImg: null, source: null, classNames: [], timer: null, scale: 1,
                view: { zoom: 1, x: 0, y: 0 } };

// Steps of trail drawn behind each robot: at 80 robots full trails cover the map.
const TRAIL_STEPS = { off: 0, short: 4, full: Infinity };

const layers = () => ({
  views: $('#layer-views').checked, links: $('#layer-links').checked,
  goals: $('#layer-goals').checked, trail: TRAIL_STEPS[$('#layer-trails').value] ?? 4,
});

// ------------------------------------------------------------------ start a mission
function missionRequest(f) {
  const body = { model: f.model.value, dataset: f.dataset.value, split: f.split.value,
                 robots: num(f.robots.value), delta: num(f.delta.value), horizon: num(f.horizon.value),
                 range: num(f.range.value), speed: num(f.speed.value), seed: num(f.seed.value), policy: f.policy.value };
  if (!f.random.checked && !f.upload.files.length) body.index = num(f.index.value);
  const text = f.removals.value.trim();
  if (text) {
    body.removals = text.split(',').map(p => {
      const [step, count] = p.split(':').map(Number);
      if (!Number.isInteger(step) || !Number.isInteger(count)) throw new Error('removals: write step:count, e.g. 6:4');
      return { step, count };
    });
  }
  for (const k of Object.keys(body)) if (body[k] === undefined || Number.isNaN(body[k])) delete body[k];
  const links = { drop: num(f.drop.value) ?? 0, late: f.late.checked, jitter: num(f.jitter.value) ?? 0 };
  if (links.drop || links.late || links.jitter) body.links = links;
  return body;
}

$('#mission-form').addEventListener('submit', async ev => {
  ev.preventDefault();
  const f = ev.target;
  clearErrors(f);
  try {
    const body = missionRequest(f);
    if (f.upload.files.length) {
      const file = f.upload.files[0];
      const up = await api('/api/maps', { method: 'POST', body: file, headers: { 'content-type': file.type || 'application/octet-stream' } });
      body.map_id = up.id;
    }
    const res = await postJson('/api/missions', body);
    openMission(res.id);
  } catch (e) { showError(f, e); }
});

// The form says what the open mission is: its model, map and every setting.
function showSettings(spec) {
  const f = $('#mission-form'), s = spec.settings;
  if ([...f.model.options].some(o => o.value === spec.model)) f.model.value = spec.model;
  if ([...f.dataset.options].some(o => o.value === spec.dataset)) f.dataset.value = spec.dataset;
  f.split.value = spec.split;
  f.random.checked = false;
  if (spec.index !== null && spec.index !== undefined) f.index.value = spec.index;
  f.robots.value = s.robots; f.delta.value = s.delta; f.horizon.value = s.horizon;
  f.range.value = s.range; f.speed.value = s.speed; f.seed.value = s.seed; f.policy.value = s.policy;
  f.removals.value = (s.removals || []).map(r => `${r.step}:${r.count}`).join(',');
  const links = s.links || {};
  f.drop.value = links.drop ?? 0; f.late.checked = !!links.late; f.jitter.value = links.jitter ?? 0;
}

// ------------------------------------------------------------------ mission view
export async function openMission(id) {
  showTab('mission');
  if (state.source) state.source.close();
  clearInterval(state.timer);
  Object.assign(state, { steps: [], current: -1, selected: null, follow: true, playing: true, view: { zoom: 1, x: 0, y: 0 } });
  $('#play').textContent = 'Pause';
  const m = await api(`/api/missions/${id}`);
  state.mission = m;
  showMissionLinks(m);
  showSettings(m.spec);
  state.classNames = m.spec.class_names || [];
  $('#mission-title').textContent = `Mission ${id} · ${m.spec.model} · ${m.spec.map_id ? 'uploaded map' : `${m.spec.dataset} ${m.spec.split} #${m.spec.index}`}`;
  setStatus(m.status);
  const img = new Image();
  img.onload = () => { state.mapImg = img; sizeCanvas(); draw(); };
  blobUrl(m.map_url).then(url => { img.src = url; }).catch(() => {});
  history.replaceState(null, '', `?mission=${id}`);
  state.source = streamEvents(m.events_url, {
    step: data => {
      state.steps.push(JSON.parse(data));
      $('#scrubber').max = state.steps.length - 1;
      if (state.follow) { state.current = state.steps.length - 1; $('#scrubber').value = state.current; draw(); }
    },
    end: async data => {
      state.source.close();
      setStatus(JSON.parse(data).status);
      state.mission = await api(`/api/missions/${id}`);
      showMissionLinks(state.mission);
      state.follow = false;
      draw();
      if (state.playing && state.steps.length) startReplay();
    },
  });
}

function setStatus(s) { $('#mission-status').textContent = s; }

// The Rerun web viewer this server hosts, opening a mission's recording.
export function viewerUrl(m) { return `/viewer/?url=${encodeURIComponent(location.origin + m.recording_url)}`; }

function showMissionLinks(m) {
  const done = m.status !== 'queued' && m.status !== 'running';
  // The live proxy (its URL is given only to a caller who may read it; with a token, the
  // page asks for health again once it has the token).
  $('#mission-live').hidden = done || !catalogue.liveProxy;
  if (catalogue.liveProxy) $('#mission-live-rerun').href = `/viewer/?url=${encodeURIComponent(catalogue.liveProxy)}`;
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
  if (state.playing && !state.follow && (state.current >= state.steps.length - 1 || !state.timer)) startReplay();
});
$('#scrubber').addEventListener('input', e => {
  state.follow = false; state.current = Number(e.target.value); draw();
});
for (const id of ['#layer-views', '#layer-links', '#layer-goals', '#layer-trails']) $(id).addEventListener('change', () => draw());

// ------------------------------------------------------------------ zoom, pan, pick
// Canvas pixels of a pointer event, and the map pixel under them (through the view).
function canvasPoint(e) {
  const c = $('#map-canvas'), r = c.getBoundingClientRect();
  return [(e.clientX - r.left) * (c.width / r.width), (e.clientY - r.top) * (c.height / r.height)];
}
function mapPoint([cx, cy]) {
  const v = state.view;
  return [(cx - v.x) / v.zoom / state.scale, (cy - v.y) / v.zoom / state.scale];
}

const canvas = $('#map-canvas');
canvas.addEventListener('wheel', e => {
  e.preventDefault();
  const [cx, cy] = canvasPoint(e), v = state.view;
  const zoom = Math.min(16, Math.max(1, v.zoom * (e.deltaY < 0 ? 1.25 : 0.8)));
  // keep the map point under the pointer where it is
  v.x = cx - (cx - v.x) * zoom / v.zoom; v.y = cy - (cy - v.y) * zoom / v.zoom; v.zoom = zoom;
  if (zoom === 1) { v.x = 0; v.y = 0; }
  draw();
}, { passive: false });
let drag = null;
canvas.addEventListener('mousedown', e => { drag = { at: canvasPoint(e), from: { ...state.view }, moved: false }; });
window.addEventListener('mousemove', e => {
  if (!drag) return;
  const [cx, cy] = canvasPoint(e);
  const dx = cx - drag.at[0], dy = cy - drag.at[1];
  if (Math.hypot(dx, dy) > 4) drag.moved = true;
  if (drag.moved && state.view.zoom > 1) { state.view.x = drag.from.x + dx; state.view.y = drag.from.y + dy; draw(); }
});
window.addEventListener('mouseup', () => { setTimeout(() => { drag = null; }, 0); });
canvas.addEventListener('dblclick', () => { state.view = { zoom: 1, x: 0, y: 0 }; draw(); });
canvas.addEventListener('click', e => {
  if (drag && drag.moved) return;
  const step = state.steps[state.current];
  if (!step) return;
  const [x, y] = mapPoint(canvasPoint(e));
  let best = null, bestD = Infinity;
  step.positions.forEach((p, i) => {
    if (!step.active[i]) return;
    const d = Math.hypot(p[0] - x, p[1] - y);
    if (d < bestD) { bestD = d; best = i; }
  });
  state.selected = bestD <= Math.max(step.view, 12 / state.scale / state.view.zoom) ? best : null;
  draw();
});

// ------------------------------------------------------------------ drawing
function star(ctx, x, y, r) {
  ctx.beginPath();
  for (let k = 0; k < 10; k++) {
    const a = -Math.PI / 2 + k * Math.PI / 5, rr = k % 2 ? r * 0.45 : r;
    ctx.lineTo(x + rr * Math.cos(a), y + rr * Math.sin(a));
  }
  ctx.closePath();
}

function segment(ctx, [x1, y1], [x2, y2]) { ctx.beginPath(); ctx.moveTo(x1, y1); ctx.lineTo(x2, y2); ctx.stroke(); }

function drawTrails(ctx, step, px, keep) {
  const first = Math.max(0, state.current - keep);
  ctx.globalAlpha = 0.55; ctx.lineWidth = 1.5;
  for (let i = 0; i < step.positions.length; i++) {
    if (!step.active[i]) continue;
    ctx.strokeStyle = colour(i); ctx.beginPath();
    for (let t = first; t <= state.current; t++) { const [x, y] = px(state.steps[t].positions[i]); t > first ? ctx.lineTo(x, y) : ctx.moveTo(x, y); }
    ctx.stroke();
  }
  ctx.globalAlpha = 1;
}

// A lost message's link: faded red, dotted, crossed at its middle.
function lostLink(ctx, a, b) {
  segment(ctx, a, b);
  const [mx, my] = [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2], r = 4;
  ctx.setLineDash([]);
  segment(ctx, [mx - r, my - r], [mx + r, my + r]); segment(ctx, [mx - r, my + r], [mx + r, my - r]);
  ctx.setLineDash([2, 3]);
}

// Delivered links dashed white, lost ones faded and crossed; thinner and fainter in a big
// team, where hundreds of links would hide the map. Returns how many of each were drawn.
function drawLinks(ctx, step, px, all) {
  const dropped = step.dropped || [];
  const big = step.positions.length > 20;
  let drawn = 0, lost = 0;
  if (all) {
    ctx.setLineDash([5, 4]); ctx.lineWidth = big ? 0.7 : 1; ctx.strokeStyle = big ? 'rgba(255,255,255,0.4)' : 'rgba(255,255,255,0.7)';
    for (const [from, to] of step.links) { segment(ctx, px(step.positions[from]), px(step.positions[to])); drawn++; }
    ctx.setLineDash([2, 3]); ctx.lineWidth = 1; ctx.strokeStyle = big ? 'rgba(248,81,73,0.35)' : 'rgba(248,81,73,0.6)';
    for (const [from, to] of dropped) { lostLink(ctx, px(step.positions[from]), px(step.positions[to])); lost++; }
  }
  if (state.selected !== null) { // the selected robot's star, on top, whatever the layers
    const i = state.selected;
    ctx.setLineDash([]); ctx.lineWidth = 3; ctx.strokeStyle = colour(i);
    for (const j of step.stars[i]) segment(ctx, px(step.positions[j]), px(step.positions[i]));
    ctx.setLineDash([2, 3]); ctx.lineWidth = 2; ctx.strokeStyle = 'rgba(248,81,73,0.8)';
    for (const [from, to] of dropped) if (to === i) lostLink(ctx, px(step.positions[from]), px(step.positions[i]));
  }
  ctx.setLineDash([]);
  return { drawn, lost };
}

// What a robot's star heard this step: the messages that arrived and those lost.
function heardText(step, i) {
  const names = js => js.map(j => 'r' + j).join(', ');
  const heard = step.stars[i], lost = (step.dropped || []).filter(([, to]) => to === i).map(([from]) => from);
  const text = `star S${heard.length}: hears ${heard.length ? names(heard) : 'nobody'}`;
  return lost.length ? `${text}; lost ${names(lost)}` : text;
}

// Each active robot: its view (filled square) or a dot, and its goal (★); returns how many.
// A big team's views are near-transparent outlines and its goals small, so that 80 robots
// leave the map readable.
function drawRobots(ctx, step, px, s, shown) {
  let drawn = 0;
  const half = step.view * s / 2, big = step.positions.length > 20;
  for (let i = 0; i < step.positions.length; i++) {
    if (!step.active[i]) continue;
    const [x, y] = px(step.positions[i]);
    ctx.strokeStyle = colour(i); ctx.fillStyle = colour(i); ctx.lineWidth = i === state.selected ? 3 : (big ? 0.8 : 1.5);
    if (shown.views) {
      ctx.globalAlpha = big ? 0.07 : 0.25; ctx.fillRect(x - half, y - half, 2 * half, 2 * half);
      ctx.globalAlpha = 1; ctx.strokeRect(x - half, y - half, 2 * half, 2 * half);
    } else {
      ctx.beginPath(); ctx.arc(x, y, i === state.selected ? 5 : 3, 0, 7); ctx.fill();
    }
    if (shown.goals) { const [gx, gy] = px(step.goals[i]); star(ctx, gx, gy, big ? 3 : Math.max(4, half * 0.6)); ctx.fill(); }
    drawn++;
  }
  return drawn;
}

function draw() {
  const c = $('#map-canvas'), ctx = c.getContext('2d');
  const s = state.scale || 1, v = state.view;
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.clearRect(0, 0, c.width, c.height);
  ctx.setTransform(v.zoom, 0, 0, v.zoom, v.x, v.y);
  if (state.mapImg) { ctx.imageSmoothingEnabled = false; ctx.drawImage(state.mapImg, 0, 0, c.width, c.height); }
  const step = state.steps[state.current];
  c.dataset.zoom = String(v.zoom);
  if (!step) { c.dataset.robotsDrawn = '0'; return; }
  $('#step-counter').textContent = `step ${step.t + 1} / ${state.mission.spec.settings.horizon}`;
  const px = p => [p[0] * s, p[1] * s];
  const shown = layers();
  if (shown.trail > 0) drawTrails(ctx, step, px, shown.trail);
  const links = drawLinks(ctx, step, px, shown.links);
  c.dataset.robotsDrawn = String(drawRobots(ctx, step, px, s, shown));
  c.dataset.linksDrawn = String(links.drawn);
  c.dataset.droppedDrawn = String(links.lost);
  ctx.setTransform(1, 0, 0, 1, 0, 0);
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
  const result = state.mission.result;
  const truth = result ? result.truth : null;
  const known = truth !== null && truth !== undefined;
  $('#team-truth').textContent = known ? (state.classNames[truth] ?? truth) : (state.mission.spec.map_id ? 'unknown (upload)' : '…');
  const v = $('#team-verdict');
  if (!known) { v.textContent = `step ${step.t + 1}`; v.className = 'verdict'; }
  else { v.textContent = pred === truth ? 'correct' : 'wrong'; v.className = `verdict ${pred === truth ? 'ok' : 'bad'}`; }
  const i = state.selected;
  if (i !== null && step.beliefs[i] && step.beliefs[i].length) {
    $('#robot-title').textContent = `Robot ${i}`;
    $('#robot-star').textContent = heardText(step, i);
    bars($('#robot-bars'), step.beliefs[i]);
  } else {
    $('#robot-title').textContent = 'Robot –'; $('#robot-star').textContent = 'click a robot'; fill($('#robot-bars'));
  }
}
