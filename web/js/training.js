// The Training page: upload a dataset, start a training, watch its curves, fly the model.

import { $, h, fill, num, clearErrors, showError, jobRow } from './dom.js';
import { api, blobUrl, streamEvents } from './api.js';
import { plot } from './plot.js';
import { catalogue, refreshCatalogue, applyModelDefaults } from './catalogue.js';
import { openMission } from './mission.js';
import { watchEvaluation } from './evaluations.js';
import { onShow, showTab } from './tabs.js';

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
  fill($('#datasets-table tbody'), catalogue.datasets.map(d => {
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
                 lr: num(f.lr.value), final_belief_weight: num(f.final_belief_weight.value),
                 weight_average: num(f.weight_average.value), seed: num(f.seed.value), keep: f.keep.value };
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
    ? `Model ${end.result.model}: validation accuracy ${end.result.validation_accuracy.toFixed(2)}% (epoch ${end.result.kept_epoch ?? end.result.epochs} of ${end.result.epochs}), ${end.result.wall_seconds.toFixed(1)} s.`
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

onShow('training', loadTrainingPage);
