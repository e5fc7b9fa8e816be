// Drives the dashboard's Training page in Debian's headless Chromium like a person would:
// drops a one-class zip (its check's error is shown), drops a good ImageFolder zip, trains
// a small model from the form while its loss and accuracy curves are drawn live, then flies
// a mission with the new model from the training's panel. Screenshots go to OUT_DIR.
// Usage: node training.mjs BASE_URL OUT_DIR GOOD_ZIP BAD_ZIP
import { mkdirSync, readFileSync } from 'node:fs';
import { join } from 'node:path';
import { fail, launch } from './launch.mjs';

const [base, outDir, goodZip, badZip] = process.argv.slice(2);
mkdirSync(outDir, { recursive: true });

const { context, page } = await launch(['--disable-gpu', '--disable-quic']);
const errors = [];
page.on('pageerror', e => errors.push(String(e)));
page.on('console', m => { if (/Content Security Policy/i.test(m.text())) errors.push(m.text()); });
page.setDefaultTimeout(120_000);

// Drops a file on the drop zone as a drag from the desktop would: a DataTransfer holding it.
async function drop(path, name) {
  const b64 = readFileSync(path).toString('base64');
  await page.evaluate(({ b64, name }) => {
    const bytes = Uint8Array.from(atob(b64), c => c.charCodeAt(0));
    const dt = new DataTransfer();
    dt.items.add(new File([bytes], name, { type: 'application/zip' }));
    const zone = document.querySelector('#drop-zone');
    zone.dispatchEvent(new DragEvent('dragover', { dataTransfer: dt, bubbles: true, cancelable: true }));
    zone.dispatchEvent(new DragEvent('drop', { dataTransfer: dt, bubbles: true, cancelable: true }));
  }, { b64, name });
}

await page.goto(base);
await page.click('nav button[data-tab=training]');
await page.waitForSelector('#datasets-table tbody tr');

// A zip with one class: refused, and the check says why.
await drop(badZip, 'one-class.zip');
await page.fill('#dataset-name', 'one-class');
await page.click('#upload-dataset');
await page.waitForFunction(() => /two classes/.test(document.querySelector('#dataset-error').textContent));

// The good one: listed with its classes.
await drop(goodZip, 'patterns.zip');
await page.fill('#dataset-name', 'patterns');
await page.click('#upload-dataset');
await page.waitForSelector('#datasets-table tr[data-name=patterns]');
const classes = await page.textContent('#datasets-table tr[data-name=patterns] td:nth-child(3)');
if (!/^3: checks, columns, stripes/.test(classes)) fail(`patterns listed with classes '${classes}'`);

// Train from the form; an invalid value is explained at its field first.
await page.selectOption('#train-form [name=dataset]', 'patterns');
await page.fill('#train-form [name=name]', 'patterns-ui');
await page.fill('#train-form [name=robots]', '0');
await page.click('#start-training');
const note = await page.waitForSelector('#train-form .field-error');
if (!/out of range/.test(await note.textContent())) fail(`field error says '${await note.textContent()}'`);
await page.fill('#train-form [name=robots]', '2');
await page.fill('#train-form [name=epochs]', '5');
await page.fill('#train-form [name=phase1]', '2');
await page.selectOption('#train-form [name=keep]', 'best');
await page.fill('#train-form [name=weight_average]', '1.5');
await page.click('#start-training');
const decayNote = await page.waitForSelector('#train-form label:has([name=weight_average]) .field-error');
if (!/strictly between 0 and 1/.test(await decayNote.textContent())) fail(`weight_average error says '${await decayNote.textContent()}'`);
await page.fill('#train-form [name=weight_average]', '0.9');
await page.fill('#train-form [name=final_belief_weight]', '0.75');
await page.click('#start-training');
await page.waitForFunction(() => /^done/.test(document.querySelector('#training-status').textContent));
await page.waitForFunction(() => Number(document.querySelector('#training-accuracy').dataset.pointsDrawn) >= 10);
const lossPoints = Number(await page.getAttribute('#training-loss', 'data-points-drawn'));
if (lossPoints < 5) fail(`the loss curve has ${lossPoints} points`);
// the summary is written once the finished training is read back: wait for it, not the status
await page.waitForFunction(() => /validation accuracy/.test(document.querySelector('#training-summary').textContent));
const summary = await page.textContent('#training-summary');
const m = /validation accuracy ([0-9.]+)%/.exec(summary);
if (!m || Number(m[1]) <= 40) fail(`training summary says '${summary}'`);
// keep: best holds a phase-2 epoch (3 to 5 of 5), and the summary says which
const kept = /\(epoch ([0-9]+) of 5\)/.exec(summary);
if (!kept || Number(kept[1]) < 3) fail(`training summary does not name a phase-2 kept epoch: '${summary}'`);
// the card of the model it made records the two settings the form sent
const settings = await page.evaluate(async () => {
  const { api } = await import('/js/api.js');
  return (await api('/api/models')).find(m => m.name === 'patterns-ui').training.settings;
});
if (settings.weight_average !== 0.9 || settings.final_belief_weight !== 0.75)
  fail(`the card's settings: weight_average ${settings.weight_average}, final_belief_weight ${settings.final_belief_weight}`);
await page.screenshot({ path: join(outDir, 'training.png'), fullPage: true });

// The new model flies a mission from here.
await page.click('#training-mission');
await page.waitForFunction(() => document.querySelector('#mission-status').textContent === 'done');
await page.waitForFunction(() => document.querySelector('#map-canvas').dataset.robotsDrawn === '2');
const title = await page.textContent('#mission-title');
if (!/patterns-ui/.test(title)) fail(`mission title '${title}'`);
await page.screenshot({ path: join(outDir, 'training-mission.png'), fullPage: true });

if (errors.length) fail(`page errors: ${errors.join('; ')}`);
await context.close();
console.log('training page: 1 passed, 0 failed');
