// Server strings that look like markup stay text: a model whose class names are HTML is
// flown, and the mission view's belief bars, the missions list and the models table must
// show those names as characters, with no element, link or refresh made of them.
// Usage: node markup.mjs BASE_URL MISSION_ID
import { fail, launch } from './launch.mjs';

const [base, mission] = process.argv.slice(2);
const { context, page } = await launch(['--disable-gpu']);
page.setDefaultTimeout(90_000);
const markup = ['<img src=x id=pwned-img>', '"><a id=pwned-a href=https:example.org>x', '<meta http-equiv=refresh content=1;url=https:example.org>'];

await page.goto(`${base}/?mission=${mission}`);
await page.waitForFunction(() => document.querySelectorAll('#team-bars .bar').length === 10);
const labels = await page.$$eval('#team-bars .bar .label', ls => ls.map(l => l.textContent));
for (const m of markup) if (!labels.includes(m)) fail(`the class name ${m} is not shown as text: ${JSON.stringify(labels)}`);
const made = () => page.evaluate(() => document.querySelectorAll('#pwned-img, #pwned-a, body meta[http-equiv]').length);
if (await made()) fail('the belief bars made elements of class names');

await page.click('nav button[data-tab=missions]');
await page.waitForFunction(() => document.querySelectorAll('#missions-table tbody tr').length > 0);
await page.click('nav button[data-tab=models]');
await page.waitForFunction(() => document.querySelectorAll('#models-table tbody tr').length > 0);
if (await made()) fail('the missions list or the models table made elements of server strings');
// A meta refresh would have left the page by now.
await page.waitForTimeout(2500);
if (!page.url().startsWith(base)) fail(`the page went to ${page.url()}`);
console.log('markup stays text');
await context.close();
