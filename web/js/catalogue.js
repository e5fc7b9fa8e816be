// What the server offers — models, datasets, the live Rerun proxy — and the mission form's
// defaults from the chosen model.

import { $, fill, options } from './dom.js';
import { api } from './api.js';

export const catalogue = { models: [], datasets: [], liveProxy: null };

// The models and datasets the forms offer; again after an upload or a finished training.
export async function refreshCatalogue(select) {
  catalogue.models = await api('/api/models');
  catalogue.datasets = await api('/api/datasets');
  const teams = catalogue.models.filter(m => m.kind === 'team');
  for (const sel of [$('#mission-form [name=model]'), $('#eval-form [name=model]')]) {
    const keep = select || sel.value;
    fill(sel, options(teams.map(m => m.name)));
    if (teams.some(m => m.name === keep)) sel.value = keep;
    else if (teams.some(m => m.name === 'mnist-star4')) sel.value = 'mnist-star4';
  }
  const names = catalogue.datasets.map(d => d.name);
  fill($('#mission-form [name=dataset]'), options(names));
  const train = $('#train-form [name=dataset]'), keep = train.value;
  fill(train, options(names));
  if (catalogue.datasets.some(d => d.name === keep)) train.value = keep;
}

export function applyModelDefaults() {
  const m = catalogue.models.find(m => m.name === $('#mission-form [name=model]').value);
  if (!m) return;
  const f = $('#mission-form');
  f.delta.value = m.delta; f.delta.max = m.delta;
  f.horizon.value = m.horizon; f.range.value = m.range; f.speed.value = m.speed;
  f.dataset.value = m.dataset;
}
