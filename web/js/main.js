// mapswarm dashboard: a client of the public REST API, nothing more. Each page is a module
// (mission, missions, evaluations, models, training); this one starts the page.

import { $, $$ } from './dom.js';
import { api, blobUrl, hasToken } from './api.js';
import { catalogue, refreshCatalogue, applyModelDefaults } from './catalogue.js';
import { openMission } from './mission.js';
import './missions.js';
import './evaluations.js';
import './models.js';
import './training.js';
import { showTab } from './tabs.js';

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
  if (!a || !hasToken()) return;
  ev.preventDefault();
  const opened = window.open('about:blank', '_blank');
  try { await api('/api/viewer-session', { method: 'POST' }); } catch (_) { /* the viewer says what it cannot read */ }
  if (opened) { opened.opener = null; opened.location = a.href; } else location.href = a.href;
});

$$('nav button').forEach(b => b.addEventListener('click', () => showTab(b.dataset.tab)));

async function init() {
  try {
    const h = await api('/api/health');
    $('#health').textContent = `${h.status} · ${h.models} models · ${h.workers} workers`;
    catalogue.liveProxy = h.rerun_proxy || null;
  } catch (e) { $('#health').textContent = 'server unreachable'; }
  await refreshCatalogue();
  // Asked for the token just now: health names the live proxy to a token holder only.
  if (!catalogue.liveProxy && hasToken()) {
    try { catalogue.liveProxy = (await api('/api/health')).rerun_proxy || null; } catch (_) { /* shown above */ }
  }
  showCluster();
  setInterval(showCluster, 5000);
  $('#mission-form [name=model]').addEventListener('change', applyModelDefaults);
  applyModelDefaults();
  const id = new URLSearchParams(location.search).get('mission');
  if (id) openMission(id);
}

// The header's view of the deployment: the processes running jobs, alive or not, and their
// threads and what each runs now (hover for each one's models).
async function showCluster() {
  let workers;
  try { workers = await api('/api/workers'); } catch (_) { return; }
  const alive = workers.filter(w => w.alive);
  const el = $('#cluster');
  el.textContent = `${alive.length} of ${workers.length} worker${workers.length === 1 ? '' : 's'} alive: `
    + alive.map(w => `${w.host} (${w.threads} thread${w.threads === 1 ? '' : 's'}`
      + `${w.running.length ? ': ' + w.running.join(', ') : ', idle'})`).join(', ');
  el.title = workers.map(w => `${w.host} pid ${w.pid}${w.alive ? '' : ' (not seen lately)'}: ${w.models.join(', ')}`).join('\n');
  el.dataset.alive = String(alive.length);
}

init();
