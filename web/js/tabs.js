// The pages of the dashboard, one shown at a time; each page module registers what to do
// when it is shown.

import { $$ } from './dom.js';

const onShown = {};

export function onShow(name, load) { onShown[name] = load; }

export function showTab(name) {
  $$('nav button').forEach(b => b.classList.toggle('active', b.dataset.tab === name));
  $$('.tab').forEach(t => t.classList.toggle('active', t.id === `tab-${name}`));
  if (onShown[name]) onShown[name]();
}
