// Opens a mission's recording in the Rerun web viewer the service hosts, in Debian's
// headless Chromium (SwiftShader WebGL; the viewer takes 30–60 s to load there), and waits
// until the robots' colours are on screen; then saves the screenshot.
// Usage: node viewer.mjs VIEWER_URL OUT_PNG '[[r,g,b], …]'
import { writeFileSync } from 'node:fs';
import { fail, launch } from './launch.mjs';

const [url, out, coloursJson] = process.argv.slice(2);
const colours = JSON.parse(coloursJson);

const { context, page } = await launch(['--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist', '--enable-webgl']);
const csp = [], offServer = [];
// The page's own scripts must run. The viewer's analytics and version checks try other
// hosts (tel.rerun.io, app.rerun.io): the page's policy refuses those connections before
// any request is made, which is the policy doing its job. Any other refusal, or any request
// that does leave for another host, is a failure.
const origin = new URL(url).origin;
page.on('console', m => {
  const t = m.text();
  const offServerConnect = /connect-src 'self'|Refused to connect/.test(t) && /https:\/\/(tel|app)\.rerun\.io/.test(t);
  if (/Content Security Policy/i.test(t) && !offServerConnect) csp.push(t);
});
page.on('request', r => { if (!r.url().startsWith(origin) && !/^(data|blob):/.test(r.url())) offServer.push(r.url()); });
await page.goto(url);
await page.waitForSelector('canvas', { timeout: 120_000 });

// Pixels of the screenshot close to a robot's colour, counted in the page itself.
const count = async (png) => page.evaluate(async ([b64, colours]) => {
  const img = new Image();
  img.src = `data:image/png;base64,${b64}`;
  await img.decode();
  const c = new OffscreenCanvas(img.width, img.height);
  const ctx = c.getContext('2d');
  ctx.drawImage(img, 0, 0);
  const d = ctx.getImageData(0, 0, img.width, img.height).data;
  let n = 0;
  for (let i = 0; i < d.length; i += 4) {
    if (colours.some(([r, g, b]) => Math.abs(d[i] - r) <= 6 && Math.abs(d[i + 1] - g) <= 6 && Math.abs(d[i + 2] - b) <= 6)) n++;
  }
  return n;
}, [png.toString('base64'), colours]);

const start = Date.now();
let shot, pixels = 0;
while (Date.now() - start < 300_000) {
  await page.waitForTimeout(5_000);
  shot = await page.screenshot();
  pixels = await count(shot);
  if (pixels > 200) break;
}
// A moment more for the rest of the layout, then the picture.
await page.waitForTimeout(3_000);
shot = await page.screenshot();
writeFileSync(out, shot);
await context.close();
if (csp.length) fail(`CSP violations (${pixels} robot-coloured pixels): ${csp.join('; ')}`);
if (offServer.length) fail(`requests off the server: ${[...new Set(offServer)].join(', ')}`);
console.log(`viewer: ${pixels} robot-coloured pixels after ${Math.round((Date.now() - start) / 1000)} s`);
