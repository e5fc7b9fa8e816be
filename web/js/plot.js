// Line plots on a canvas: the reports' curves, training curves and Table III.

import { colour } from './dom.js';

// About eight round values (1, 2 or 5 × 10^k apart) between x0 and x1, for a dense axis.
function roundTicks(x0, x1) {
  const raw = (x1 - x0) / 8, mag = 10 ** Math.floor(Math.log10(raw || 1));
  const step = [1, 2, 5, 10].map(m => m * mag).find(s => s >= raw) || 10 * mag;
  const out = [];
  for (let x = Math.ceil(x0 / step) * step; x <= x1 + 1e-9; x += step) out.push(Number(x.toFixed(6)));
  return out;
}

// 1, 2 and 5 × 10^k between x0 and x1 for a log axis; only the powers of ten past 3 decades.
function logTicks(x0, x1) {
  const out = [], steps = Math.log10(x1 / x0) > 3 ? [1] : [1, 2, 5];
  for (let k = Math.floor(Math.log10(x0)); 10 ** k <= x1; k++) {
    for (const m of steps) if (m * 10 ** k >= x0 && m * 10 ** k <= x1) out.push(Number((m * 10 ** k).toPrecision(1)));
  }
  return out;
}

// `logX`: x on a log scale (Table III's minutes run from seconds to hours), positive x only.
export function plot(canvas, series, [xl, yl], hline, extra, { logX = false } = {}) {
  const ctx = canvas.getContext('2d');
  const W = canvas.width, H = canvas.height, L = 60, R = 160, T = 20, B = 45;
  ctx.clearRect(0, 0, W, H);
  const shown = p => p[1] !== null && p[1] !== undefined && (!logX || p[0] > 0);
  const all = Object.values(series).flat().concat(Object.values(extra).flat()).filter(shown);
  if (hline) all.push([all.length ? all[0][0] : 0, hline.y]);
  if (!all.length) { canvas.dataset.pointsDrawn = '0'; return; }
  const xs = all.map(p => p[0]), ys = all.map(p => p[1]);
  let x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (x0 === x1) [x0, x1] = logX ? [x0 / 2, x1 * 2] : [x0 - 1, x1 + 1];
  const pad = (y1 - y0) * 0.1 || 1; y0 -= pad; y1 += pad;
  const fx = logX ? Math.log10 : x => x;
  const X = x => L + (fx(x) - fx(x0)) / (fx(x1) - fx(x0)) * (W - L - R), Y = y => H - B - (y - y0) / (y1 - y0) * (H - T - B);
  ctx.strokeStyle = '#8b98a5'; ctx.fillStyle = '#8b98a5'; ctx.font = '12px sans-serif'; ctx.lineWidth = 1;
  ctx.beginPath(); ctx.moveTo(L, T); ctx.lineTo(L, H - B); ctx.lineTo(W - R, H - B); ctx.stroke();
  for (let k = 0; k <= 4; k++) {
    const y = y0 + (y1 - y0) * k / 4; ctx.fillText(y.toFixed(1), 8, Y(y) + 4);
    ctx.globalAlpha = 0.15; ctx.beginPath(); ctx.moveTo(L, Y(y)); ctx.lineTo(W - R, Y(y)); ctx.stroke(); ctx.globalAlpha = 1;
  }
  // Many x values (a loss curve per batch): label only the whole ones.
  const ticks = [...new Set(xs)];
  (logX ? logTicks(x0, x1) : ticks.length > 12 ? roundTicks(x0, x1) : ticks).forEach(x => ctx.fillText(String(x), X(x) - 6, H - B + 16));
  ctx.fillText(xl, (W - R) / 2, H - 8);
  ctx.save(); ctx.translate(14, H / 2 + 30); ctx.rotate(-Math.PI / 2); ctx.fillText(yl, 0, 0); ctx.restore();
  let points = 0, k = 0;
  const draw = (name, pts, dashed) => {
    const c = colour(k++), drawn = pts.filter(shown);
    ctx.strokeStyle = c; ctx.fillStyle = c; ctx.lineWidth = 2; ctx.setLineDash(dashed ? [6, 4] : []);
    ctx.beginPath();
    drawn.forEach((p, i) => i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1])));
    ctx.stroke(); ctx.setLineDash([]);
    for (const p of drawn) { ctx.beginPath(); ctx.arc(X(p[0]), Y(p[1]), 4, 0, 7); ctx.fill(); points++; }
    ctx.fillText(name, W - R + 10, T + 16 * k);
  };
  for (const [name, pts] of Object.entries(series)) draw(name, pts, false);
  for (const [name, pts] of Object.entries(extra)) draw(name, pts, true);
  if (hline) {
    ctx.strokeStyle = '#3fb950'; ctx.setLineDash([3, 3]); ctx.beginPath(); ctx.moveTo(L, Y(hline.y)); ctx.lineTo(W - R, Y(hline.y)); ctx.stroke();
    ctx.setLineDash([]); ctx.fillStyle = '#3fb950'; ctx.fillText(hline.label, W - R + 10, T + 16 * (++k));
  }
  canvas.dataset.pointsDrawn = String(points);
  canvas.dataset.xScale = logX ? 'log' : 'linear';
}
