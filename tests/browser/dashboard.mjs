// Drives the dashboard in Debian's headless Chromium like a person would:
// start a 10-robot mission from the form, watch it to the end, check what is drawn,
// then run an evaluation and check its plot. Screenshots go to OUT_DIR.
// With TOKEN, the server was started with --token: the dashboard must ask for it once and
// keep it for the tab. A Content-Security-Policy violation is a failure.
// Usage: node dashboard.mjs BASE_URL OUT_DIR [TOKEN]
import { mkdirSync } from 'node:fs';
import { join } from 'node:path';
import { fail, launch } from './launch.mjs';

const [base, outDir, token] = process.argv.slice(2);
mkdirSync(outDir, { recursive: true });

const { context, page } = await launch(['--disable-gpu', '--disable-quic']);
const errors = [];
page.on('pageerror', e => errors.push(String(e)));
page.on('console', m => { if (/Content Security Policy/i.test(m.text())) errors.push(m.text()); });
let dialogs = 0;
page.on('dialog', d => { dialogs++; d.accept(token || ''); });
page.setDefaultTimeout(90_000);

await page.goto(base);
await page.waitForFunction(() => document.querySelectorAll('#mission-form [name=model] option').length > 0);
// The header shows the cluster: this server's own pools, alive.
await page.waitForFunction(() => document.querySelector('#cluster').dataset.alive === '1');

// An invalid value is explained next to its field, with the API's message.
await page.fill('#mission-form [name=robots]', '0');
await page.click('#start-mission');
const note = await page.waitForSelector('#mission-form .field-error');
const noteText = await note.textContent();
if (!/out of range/.test(noteText)) fail(`field error says '${noteText}'`);

// A real 10-robot mission.
await page.selectOption('#mission-form [name=model]', 'mnist-star4');
await page.fill('#mission-form [name=robots]', '10');
await page.fill('#mission-form [name=index]', '3');
await page.click('#start-mission');
await page.waitForFunction(() => document.querySelector('#mission-status').textContent === 'done');
await page.waitForFunction(() => document.querySelector('#map-canvas').dataset.robotsDrawn === '10');
const bars = await page.$$eval('#team-bars .bar', b => b.length);
if (bars !== 10) fail(`team belief panel has ${bars} bars, expected 10 classes`);
const predicted = (await page.textContent('#team-prediction')).trim();
if (!/^[0-9]$/.test(predicted)) fail(`predicted class shown as '${predicted}'`);
const truth = (await page.textContent('#team-truth')).trim();
if (truth !== '0') fail(`true class of MNIST test #3 shown as '${truth}' (it is 0)`);
// Click the first robot: its star and its own belief appear.
const pos = await page.evaluate(async () => {
  const id = new URLSearchParams(location.search).get('mission');
  const saved = sessionStorage.getItem('mapswarm-token');
  const res = await fetch(`/api/missions/${id}/events`, { headers: saved ? { authorization: `Bearer ${saved}` } : {} });
  const text = await res.text();
  const steps = text.split('\n').filter(l => l.startsWith('data:')).map(l => JSON.parse(l.slice(5))).filter(d => d.positions);
  return steps[steps.length - 1].positions[0];
});
await page.fill('#scrubber', '11');
await page.dispatchEvent('#scrubber', 'input');
const box = await page.$eval('#map-canvas', c => { const r = c.getBoundingClientRect(); return { x: r.left, y: r.top, w: r.width, h: r.height, cw: c.width }; });
const scale = box.w / 28;
await page.mouse.click(box.x + pos[0] * scale, box.y + pos[1] * scale);
await page.waitForFunction(() => document.querySelectorAll('#robot-bars .bar').length === 10);
const starText = await page.textContent('#robot-star');
if (!/^star S\d/.test(starText)) fail(`robot panel says '${starText}'`);
await page.screenshot({ path: join(outDir, 'mission.png'), fullPage: true });

// Layers switch off and on; the wheel zooms the map and a double-click shows it whole.
const linksShown = await page.$eval('#map-canvas', c => c.dataset.linksDrawn);
await page.uncheck('#layer-links');
await page.waitForFunction(() => document.querySelector('#map-canvas').dataset.linksDrawn === '0');
await page.check('#layer-links');
await page.waitForFunction(n => document.querySelector('#map-canvas').dataset.linksDrawn === n, linksShown);
await page.uncheck('#layer-views');
await page.waitForFunction(() => document.querySelector('#map-canvas').dataset.robotsDrawn === '10');
await page.check('#layer-views');
await page.mouse.move(box.x + box.w / 2, box.y + box.h / 2);
await page.mouse.wheel(0, -300);
await page.waitForFunction(() => Number(document.querySelector('#map-canvas').dataset.zoom) > 1);
await page.dblclick('#map-canvas');
await page.waitForFunction(() => document.querySelector('#map-canvas').dataset.zoom === '1');
// The form shows the settings of the mission that is open, whatever it held before.
await page.fill('#mission-form [name=robots]', '7');
await page.reload();
await page.waitForFunction(() => document.querySelector('#mission-status').textContent === 'done');
const formRobots = await page.inputValue('#mission-form [name=robots]');
if (formRobots !== '10') fail(`the open 10-robot mission's form says ${formRobots} robots`);

// The mission view links its recording and the Rerun viewer.
const rerunLink = await page.getAttribute('#mission-rerun', 'href');
// With a token, the recording's URL is signed (the viewer cannot send the token).
const linked = token ? /^\/viewer\/\?url=.*recording\.rrd%3Fticket%3D\d+\.[0-9a-f]{64}$/ : /^\/viewer\/\?url=.*recording\.rrd$/;
if (!linked.test(rerunLink)) fail(`Open in Rerun links to '${rerunLink}'`);
// Missions list shows it with a recording link and an Open in Rerun link.
await page.click('nav button[data-tab=missions]');
await page.waitForSelector('#missions-table tbody tr a[data-filename$=".rrd"]');
await page.waitForSelector('#missions-table tbody tr a[href^="/viewer/?url="]');

// 80 robots over lossy links: the default view stays readable (short trails, faint links),
// lost links are drawn apart from delivered ones, and a robot's panel says what it heard.
await page.click('nav button[data-tab=mission]');
await page.selectOption('#mission-form [name=model]', 'mnist-star4');
await page.fill('#mission-form [name=robots]', '80');
await page.fill('#mission-form [name=index]', '3');
await page.fill('#mission-form [name=drop]', '0.3');
await page.click('#start-mission');
await page.waitForFunction(() => document.querySelector('#mission-status').textContent === 'done', null, { timeout: 120_000 });
await page.waitForFunction(() => document.querySelector('#map-canvas').dataset.robotsDrawn === '80');
// pause the replay that follows the end and pick step 7, again until it holds: the end's
// handler reads the mission back before it starts its replay
await page.waitForFunction(() => {
  if (document.querySelector('#step-counter').textContent === 'step 7 / 12' && document.querySelector('#play').textContent === 'Play') return true;
  if (document.querySelector('#play').textContent === 'Pause') document.querySelector('#play').click();
  const s = document.querySelector('#scrubber');
  s.value = '6'; s.dispatchEvent(new Event('input'));
  return false;
}, null, { polling: 300 });
await page.waitForTimeout(1_000);
await page.waitForFunction(() => document.querySelector('#step-counter').textContent === 'step 7 / 12');
const drawn80 = await page.$eval('#map-canvas', c => ({ links: Number(c.dataset.linksDrawn), lost: Number(c.dataset.droppedDrawn) }));
if (!(drawn80.links > 0 && drawn80.lost > 0)) fail(`80 robots at p = 0.3: ${JSON.stringify(drawn80)} links and lost links drawn`);
const trails = await page.inputValue('#layer-trails');
if (trails !== 'short') fail(`trails default to '${trails}'`);
const lossy = await page.evaluate(async () => {
  const id = new URLSearchParams(location.search).get('mission');
  const saved = sessionStorage.getItem('mapswarm-token');
  const res = await fetch(`/api/missions/${id}/events`, { headers: saved ? { authorization: `Bearer ${saved}` } : {} });
  const steps = (await res.text()).split('\n').filter(l => l.startsWith('data:')).map(l => JSON.parse(l.slice(5))).filter(d => d.positions);
  const step = steps[6];
  // of the robots that lost a message, the one farthest from any other: a click picks it
  const room = i => Math.min(...step.positions.map((p, j) => j === i ? Infinity : Math.hypot(p[0] - step.positions[i][0], p[1] - step.positions[i][1])));
  const robot = [...new Set(step.dropped.map(([, to]) => to))].sort((a, b) => room(b) - room(a))[0];
  return { robot, at: step.positions[robot] };
});
// filling the form's links scrolled the page: the map back into view before the click
const box80 = await page.$eval('#map-canvas', c => { c.scrollIntoView(); const r = c.getBoundingClientRect(); return { x: r.left, y: r.top, w: r.width }; });
await page.mouse.click(box80.x + lossy.at[0] * box80.w / 28, box80.y + lossy.at[1] * box80.w / 28);
const said = await page.waitForFunction(() => /lost r\d/.test(document.querySelector('#robot-star').textContent), null, { timeout: 10_000 })
  .then(() => null, () => page.textContent('#robot-star'));
await page.screenshot({ path: join(outDir, 'mission-80.png'), fullPage: true });
if (said !== null) fail(`robot ${lossy.robot} lost a message at step 6, and its panel says '${said}' (${JSON.stringify(lossy)})`);

// An evaluation, drawn as a plot.
await page.click('nav button[data-tab=evaluations]');
await page.selectOption('#eval-form [name=model]', 'mnist-star4');
await page.selectOption('#eval-form [name=experiment]', 'accuracy');
await page.fill('#eval-form [name=robots]', '1,5,10');
await page.fill('#eval-form [name=samples]', '200');
await page.fill('#eval-form [name=seeds]', '1');
await page.click('#start-eval');
await page.waitForFunction(() => /· done/.test(document.querySelector('#report-title').textContent));
await page.waitForFunction(() => Number(document.querySelector('#plot').dataset.pointsDrawn) >= 3);
const rows = await page.$$eval('#report-table tbody tr', r => r.length);
if (rows < 3) fail(`report table has ${rows} rows`);

// Table III, from the committed report: one curve point per epoch of every Complete-⟨N⟩ run
// and one table row per N.
const tableIII = await page.evaluate(async t => {
  const r = await fetch('/api/reports/training-time', { headers: t ? { Authorization: `Bearer ${t}` } : {} });
  return r.ok ? r.json() : null;
}, token);
if (!tableIII || tableIII.rows.length < 5) fail('no Table III report with five team sizes is served');
const curvePoints = tableIII.rows.reduce((n, r) => n + r.curve.length, 0);
await page.waitForFunction(n => Number(document.querySelector('#training-time-plot').dataset.pointsDrawn) >= n, curvePoints);
// The runs last from seconds (N = 10's first epochs) to hundreds of minutes (N = 80): on a
// linear axis the small teams' curves would sit in the plot's first pixels.
const timeScale = await page.$eval('#training-time-plot', c => c.dataset.xScale);
if (timeScale !== 'log') fail(`Table III's minutes are drawn on a ${timeScale} axis, not a log one`);
const timeRows = await page.$$eval('#training-time-table tbody tr', r => r.map(x => x.dataset.robots));
if (timeRows.join(',') !== tableIII.rows.map(r => r.robots).join(',')) fail(`Table III rows ${timeRows} on the page`);
const machineCells = await page.$$eval('#training-time-table tbody tr', r => r.map(x => x.lastElementChild.textContent));
const machinesServed = tableIII.rows.map(r => (r.machines || []).join(' + ') || 'not recorded');
if (machineCells.join('|') !== machinesServed.join('|')) fail(`Table III machines ${machineCells} on the page, ${machinesServed} served`);
await page.screenshot({ path: join(outDir, 'evaluation.png'), fullPage: true });

// The links experiment from the form: accuracy against the drop rate, a curve per model and
// team size; and the committed comparisons beyond the paper, drawn beside it.
await page.selectOption('#eval-form [name=model]', 'mnist-star4-short');
await page.selectOption('#eval-form [name=experiment]', 'links');
await page.fill('#eval-form [name=compare]', 'mnist-gnn-mean');
await page.fill('#eval-form [name=robots]', '5,20');
await page.fill('#eval-form [name=drop_rates]', '0,0.5');
await page.fill('#eval-form [name=samples]', '100');
await page.fill('#eval-form [name=seeds]', '1');
await page.click('#start-eval');
await page.waitForFunction(() => /links · done/.test(document.querySelector('#report-title').textContent), null, { timeout: 180_000 });
await page.waitForFunction(() => Number(document.querySelector('#plot').dataset.pointsDrawn) === 8);
const linkRows = await page.$$eval('#report-table tbody tr', r => r.length);
if (linkRows !== 8) fail(`links report has ${linkRows} rows, expected 2 models × 2 team sizes × 2 drop rates`);
await page.waitForFunction(() => Number(document.querySelector('#fusions-plot').dataset.pointsDrawn) >= 20
  && Number(document.querySelector('#links-plot').dataset.pointsDrawn) >= 12);
await page.screenshot({ path: join(outDir, 'evaluation-links.png'), fullPage: true });

if (errors.length) fail(`page errors: ${errors.join('; ')}`);
if (token && dialogs !== 1) fail(`the dashboard asked for the token ${dialogs} times (once expected)`);
if (!token && dialogs !== 0) fail(`the dashboard asked for a token the server does not need`);
await context.close();
console.log('dashboard: 1 passed, 0 failed');
