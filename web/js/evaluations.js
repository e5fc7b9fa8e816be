// The Evaluations page: start one, follow its progress, draw its report; Table III.

import { $, h, fill, num, clearErrors, showError, jobRow, table } from './dom.js';
import { api } from './api.js';
import { plot } from './plot.js';
import { onShow } from './tabs.js';

const evaluation = { timer: null };

$('#eval-form [name=experiment]').addEventListener('change', e => {
  const f = $('#eval-form');
  f.robots.value = { accuracy: '1,5,10', scale: '5,10,20,40,80', removal: '20', horizon: '1,5,10', links: '5,20,80' }[e.target.value];
  f.horizon.value = e.target.value === 'horizon' ? 30 : (e.target.value === 'removal' ? 10 : '');
});
$('#eval-form').addEventListener('submit', async ev => {
  ev.preventDefault();
  const f = ev.target;
  clearErrors(f);
  const body = { model: f.model.value, experiment: f.experiment.value,
                 robots: f.robots.value.split(',').filter(x => x.trim()).map(Number),
                 horizon: num(f.horizon.value), seeds: num(f.seeds.value), samples: num(f.samples.value) };
  const list = v => v.split(',').map(x => x.trim()).filter(x => x);
  if (list(f.compare.value).length) body.compare = list(f.compare.value);
  if (f.experiment.value === 'links') {
    if (list(f.drop_rates.value).length) body.drop_rates = list(f.drop_rates.value).map(Number);
    body.late = f.late.checked ? [false, true] : [false];
  }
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
  loadBeyond();
}

// The committed comparisons beyond the paper: Table II with gnn-mean and attention, and
// accuracy against the drop rate at 5, 20 and 80 robots.
async function loadBeyond() {
  let fusions, links;
  try { [fusions, links] = await Promise.all([api('/api/reports/fusions'), api('/api/reports/links')]); } catch (_) { $('#beyond-panel').hidden = true; return; }
  $('#beyond-panel').hidden = false;
  plot($('#fusions-plot'), reportSeries(fusions), ['robots N (trained on 5)', 'accuracy %'], null, {});
  // on-time rows only: twelve curves read; the late ones are in the report and RESULTS.md
  const onTime = { ...links, rows: links.rows.filter(row => !(row.links && row.links.late)) };
  plot($('#links-plot'), reportSeries(onTime), ['drop rate p (messages on time)', 'accuracy %'], null, {});
  $('#beyond-note').textContent = `${fusions.samples} and ${links.samples} ${fusions.dataset} ${fusions.split} maps · seeds ${fusions.seeds.join(', ')} · T = ${fusions.request.horizon}`;
}

// A report's curves: x the team size (or the removed robots, or the drop rate), a curve per
// model (and hearing, team size and lateness where the experiment varies them).
function reportSeries(r) {
  const exp = r.experiment, series = {};
  const hearingLabel = { all_others: ' (hears all)', first_slots: ' (first N−1)' };
  const yKey = exp === 'horizon' ? 'horizon_needed' : 'accuracy';
  for (const row of r.rows) {
    const links = row.links || { drop: 0, late: false };
    const name = exp === 'links'
      ? `${row.model} N=${row.robots}${links.late ? ' late' : ''}`
      : row.model + (hearingLabel[row.hearing] || '');
    const x = exp === 'links' ? links.drop : (exp === 'removal' ? row.removed : row.robots);
    (series[name] = series[name] || []).push([x, row[yKey]]);
  }
  return series;
}

// Table III: each Complete-⟨N⟩ run's validation accuracy against its training minutes, and
// when (if ever) it reached Star-⟨5⟩'s accuracy at N. The minutes run from
// under one (N = 10's first epochs) to hundreds (N = 80), so they are drawn on a log axis.
async function loadTrainingTime() {
  let r;
  try { r = await api('/api/reports/training-time'); } catch (_) { $('#training-time-panel').hidden = true; return; }
  $('#training-time-panel').hidden = false;
  const series = {};
  for (const row of r.rows) series[`Complete-⟨${row.robots}⟩`] = row.curve.map(([s, a]) => [s / 60, a]);
  const lowest = Math.min(...r.rows.map(x => x.target));
  plot($('#training-time-plot'), series, ['training minutes (log scale)', 'validation accuracy % at N'], { label: `Star-⟨5⟩ target ≥ ${lowest.toFixed(2)}%`, y: lowest }, {}, { logX: true });
  const min = s => (s / 60).toFixed(1);
  const time = x => x.seconds_to_target !== null && x.seconds_to_target !== undefined
    ? `${min(x.seconds_to_target)} min` : `> ${min(x.seconds_trained)} min (not reached)`;
  fill($('#training-time-table'),
    table(['robots N', 'Star-⟨5⟩ target', 'best reached', 'training time to target', 'epochs', 'machine'],
      r.rows.map(x => h('tr', { dataset: { robots: x.robots } }, h('td', {}, x.robots), h('td', {}, `${x.target.toFixed(2)}%`),
        h('td', {}, `${x.best_validation.toFixed(2)}%`), h('td', {}, time(x)), h('td', {}, x.epochs_trained),
        h('td', {}, (x.machines || []).join(' + ') || 'not recorded')))),
    h('p', { className: 'muted' }, `${r.validation} · ${r.star_model} itself trained ${min(r.star_training_seconds)} min`));
}

export async function watchEvaluation(id) {
  clearInterval(evaluation.timer);
  const tick = async () => {
    const e = await api(`/api/evaluations/${id}`);
    const row = $(`#evals-table tr[data-id="${id}"]`);
    if (row) { $('progress', row).value = e.progress; row.children[4].textContent = e.status; }
    $('#report-title').textContent = `Report ${id} · ${e.spec.request.experiment} · ${e.status} (${Math.round(100 * e.progress)}%)`;
    if (e.status !== 'queued' && e.status !== 'running') {
      clearInterval(evaluation.timer);
      if (e.report) renderReport(e);
    }
  };
  await tick();
  evaluation.timer = setInterval(tick, 700);
}

function renderReport(e) {
  const r = e.report;
  const exp = r.experiment;
  const series = reportSeries(r);
  const labels = { accuracy: ['robots N', 'accuracy %'], scale: ['robots N', 'accuracy %'], removal: ['robots removed', 'accuracy %'], horizon: ['robots N', 'horizon T needed'], links: ['drop rate p', 'accuracy %'] }[exp];
  const extra = exp === 'horizon' ? { 'N·T': r.rows.filter(x => x.robot_steps_needed).map(x => [x.robots, x.robot_steps_needed]) } : {};
  plot($('#plot'), series, labels, r.centralized ? { label: `${r.centralized.model} (full image)`, y: r.centralized.accuracy } : null, extra);
  const cols = ['model', 'hearing', 'robots', 'horizon', 'removed', 'drop', 'late', 'accuracy', 'std', 'team_accuracy', 'horizon_needed', 'robot_steps_needed'];
  const fmt = v => typeof v === 'number' && !Number.isInteger(v) ? v.toFixed(2) : (v ?? '');
  const cell = (row, c) => c === 'drop' || c === 'late' ? (row.links ? row.links[c] : '') : row[c];
  const rows = r.rows.map(row => h('tr', {}, cols.map(c => h('td', {}, fmt(cell(row, c))))));
  if (r.centralized) {
    rows.push(h('tr', {}, [r.centralized.model, '', 'full image', '', '', r.centralized.accuracy.toFixed(2)].map(v => h('td', {}, v))));
  }
  fill($('#report-table'), table(cols, rows),
    h('p', { className: 'muted' }, `${r.samples} ${r.dataset} ${r.split} maps · seeds ${r.seeds.join(', ')} · view ${r.observation_percent.toFixed(2)}% of the map · δ=${r.delta} · ${Math.round(r.robot_steps_per_s)} robot-steps/s`));
  const a = $('#report-csv'); a.href = e.csv_url; a.dataset.download = e.csv_url; a.dataset.filename = `${e.id}.csv`; a.hidden = false;
}

onShow('evaluations', loadEvaluations);
