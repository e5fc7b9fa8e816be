// The Models page: every model the server serves, with its card.

import { h, fill, $ } from './dom.js';
import { catalogue } from './catalogue.js';
import { onShow } from './tabs.js';

function renderModels() {
  fill($('#models-table tbody'), catalogue.models.map(m => {
    const test = m.test_accuracy && m.test_accuracy.rows ? m.test_accuracy.rows.map(r => `N=${r.robots}: ${r.accuracy.toFixed(2)}%`).join(', ') : '';
    return h('tr', {}, [m.name, m.fusion, m.dataset, m.delta, m.robots, m.horizon,
      `${m.obs}px (${m.observation_percent.toFixed(2)}%)`, m.range, m.speed,
      m.validation_accuracy !== null ? `${m.validation_accuracy.toFixed(2)}%` : '', test].map(v => h('td', {}, v)));
  }));
}

onShow('models', renderModels);
