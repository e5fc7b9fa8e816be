// The Missions page: recent missions with their recordings.

import { h, fill, $ } from './dom.js';
import { api } from './api.js';
import { openMission, viewerUrl } from './mission.js';
import { onShow } from './tabs.js';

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

onShow('missions', loadMissions);
