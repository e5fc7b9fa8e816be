// Debian's headless Chromium in a fresh profile, as every browser test starts it.
import { chromium } from 'playwright-core';
import { mkdtempSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';

export const fail = (msg) => { console.error(`FAIL: ${msg}`); process.exit(1); };

// `args`: what this test needs on top of the quiet, sandbox-free defaults.
export async function launch(args) {
  const context = await chromium.launchPersistentContext(mkdtempSync(join(tmpdir(), 'mapswarm-chromium-')), {
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    headless: true,
    viewport: { width: 1400, height: 900 },
    args: ['--headless', '--no-sandbox', '--no-first-run', '--disable-background-networking',
           '--disable-component-update', '--disable-sync', ...args],
  });
  const page = context.pages()[0] || await context.newPage();
  // SwiftShader renders WebGL on the CPU: on a slow 2-core machine one screenshot of the
  // Rerun viewer took over playwright's default 30 s
  page.setDefaultTimeout(180_000);
  return { context, page };
}
