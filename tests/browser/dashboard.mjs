// The dashboard in a real browser: headless Chromium (Debian's, driven by
// playwright-core) against a running `chaoslab serve` at CHAOSLAB_URL.
//
// It submits three of the repository's examples through the form: the
// Duffing bifurcation sweep of Figure 3 (a second or so), whose progress
// bar must move through intermediate values as live events arrive; a long
// sweep that it cancels with the page's button; and the five-bar
// simulation of Figure 8, whose progress bar must reach 100 % and whose
// phase portrait must load as an image; and the Lorenz spectrum example,
// whose indicator cards and running-estimate figure must show. The fleet
// panel must show the server running a shard of the long sweep, and a
// job's page who ran its shards. Any console error, page
// error or failed API response fails the run, so a content security policy
// violation or a broken request cannot pass unnoticed. With CHAOSLAB_TOKEN
// set it first answers the page's token dialog (the server must require
// that token); with SCREENSHOT set it saves a 1280 x 800 screenshot there.
// With READ_ONLY=1 the token is one of scope `read`, and the script checks
// instead that OTHER_JOB (submitted by OTHER_NAME's token) is listed with
// its submitter and that the page offers no form and no button.
import { chromium } from 'playwright-core';
import { mkdtempSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';

const base = process.env.CHAOSLAB_URL;
const token = process.env.CHAOSLAB_TOKEN || '';
const screenshot = process.env.SCREENSHOT || '';
const readOnly = process.env.READ_ONLY === '1';
const timeout = Number(process.env.BROWSER_TIMEOUT_MS || 60000);
if (!base) throw new Error('set CHAOSLAB_URL to the server under test');

const started = Date.now();
const step = (text) => console.log(`[${((Date.now() - started) / 1000).toFixed(1)} s] ${text}`);

const profile = mkdtempSync(join(tmpdir(), 'chaoslab-chromium-'));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  args: [
    '--no-sandbox',
    '--disable-gpu',
    '--disable-quic',
    '--no-first-run',
    '--disable-background-networking',
    '--disable-component-update',
    '--disable-sync',
  ],
  viewport: { width: 1280, height: 800 },
  deviceScaleFactor: 1,
});
context.setDefaultTimeout(timeout);

const problems = [];
let signedIn = !token;
// Refusals the script provokes on purpose (an invalid spec; a read
// token's cancel).
let expectRefusal = false;
let expectForbidden = false;

try {
  const page = context.pages()[0] || (await context.newPage());
  page.on('pageerror', (error) => problems.push(`page error: ${error.message}`));
  page.on('console', (message) => {
    // Before the token is given, the page's first API call is refused on
    // purpose (that is how it learns it needs one).
    const provoked = (!signedIn && /401/.test(message.text())) || (expectRefusal && /422/.test(message.text()))
      || (expectForbidden && /403/.test(message.text()));
    if (message.type() === 'error' && !provoked) {
      problems.push(`console error: ${message.text()}`);
    }
  });
  page.on('response', (response) => {
    const status = response.status();
    if (status >= 400 && !(status === 401 && !signedIn) && !(status === 422 && expectRefusal)
      && !(status === 403 && expectForbidden)) {
      problems.push(`HTTP ${status} from ${response.url()}`);
    }
  });

  step(`opening ${base}/`);
  await page.goto(`${base}/`);
  if (token) {
    await page.waitForSelector('#token-dialog[open]');
    step('the page asks for a token');
    signedIn = true;
    await page.fill('#token', token);
    await page.click('#token-form button[type=submit]');
  }
  await page.waitForSelector('#connection[data-state="live"]');
  step('live event stream connected');

  if (readOnly) {
    await readOnlyChecks(page);
  } else {
    await exercise(page);
  }

  if (problems.length) throw new Error(`the page reported problems:\n  ${problems.join('\n  ')}`);
  step('dashboard test passed');
} finally {
  await context.close();
  rmSync(profile, { recursive: true, force: true });
}

// Everything a token that may submit does: the form, the live bars, a
// cancel, the figures and downloads.
async function exercise(page) {
  const submit = async (example) => {
    await page.selectOption('#example', example);
    const spec = JSON.parse(await page.inputValue('#spec'));
    if (!spec.kind) throw new Error(`the ${example} example did not fill the form`);
    const before = page.url();
    await page.click('#submit');
    await page.waitForFunction((old) => location.href !== old && /#\/jobs\/[0-9a-f-]{36}$/.test(location.hash), before);
    const id = new URL(page.url()).hash.split('/').pop();
    await page.waitForSelector(`li.job-row[data-id="${id}"]`);
    step(`submitted ${example} as ${id}`);
    return id;
  };

  // An invalid spec is refused with its field errors shown, and no job.
  expectRefusal = true;
  await page.fill('#spec', '{"kind": "simulate", "model": {"type": "duffing"}, "integrator": {"method": "rk5"}}');
  await page.click('#submit');
  await page.waitForSelector('#submit-errors:not([hidden]) code');
  const refusal = await page.textContent('#submit-errors');
  if (!refusal.includes('/integrator/method') || refusal.includes('null')) {
    throw new Error(`the refusal reads: ${refusal}`);
  }
  expectRefusal = false;
  step('an invalid spec was refused with its field errors');

  // Every value the job page's bar shows on its way, as live events move it.
  const watchBar = () => page.evaluate(() => {
    window.__seen = [];
    const bar = document.getElementById('job-progress');
    window.__seen.push(Number(bar.getAttribute('aria-valuenow')));
    new MutationObserver(() => window.__seen.push(Number(bar.getAttribute('aria-valuenow'))))
      .observe(bar, { attributes: true, attributeFilter: ['aria-valuenow'] });
  });
  const barValues = async () => {
    const seen = await page.evaluate(() => window.__seen);
    for (let i = 1; i < seen.length; i++) {
      if (seen[i] < seen[i - 1]) throw new Error(`the progress bar went back: ${seen.join(' → ')}`);
    }
    return seen;
  };

  const sweep = await submit('fig3-duffing-bifurcation');
  await watchBar();
  await page.waitForSelector(`li.job-row[data-id="${sweep}"][data-status="succeeded"]`);
  await page.waitForSelector('#job-progress[aria-valuenow="100"]');
  const moving = await barValues();
  if (!moving.some((v) => v > 0 && v < 100)) {
    throw new Error(`the bar showed no progress on its way: ${moving.join(' → ')}`);
  }
  step(`the sweep's bar moved live (${moving.join(' → ')})`);
  await page.waitForFunction(() => {
    const img = document.querySelector('#figures img[data-kind="bifurcation"]');
    return img && img.complete && img.naturalWidth > 0;
  });
  step('the sweep succeeded and its bifurcation diagram loaded');
  // Which processes ran its shards, on the job's page.
  await page.waitForFunction(() => /Shards/.test(document.getElementById('job-meta').textContent)
    && document.querySelector('#job-meta .ran-by .chip'));
  step(`its page names who ran its shards (${await page.textContent('#job-meta .ran-by')})`);

  const long = await submit('fig7-five-bar-sweep');
  await page.waitForSelector(`li.job-row[data-id="${long}"][data-status="running"]`);
  // The fleet (GET /v1/workers, polled): this server, running a shard of it.
  await page.waitForSelector(`#fleet li.worker-row[data-role="serve"] .shards a[href="#/jobs/${long}"]`);
  step(`the fleet shows the server running it: ${await page.textContent('#fleet-count')}`);
  await page.click('.job-actions button');
  await page.waitForSelector(`#job-status[data-status="cancelled"]`);
  await page.waitForSelector(`li.job-row[data-id="${long}"][data-status="cancelled"]`);
  step('the long sweep was cancelled from its page');

  const id = await submit('fig8-five-bar-1200rpm-l3-0.151');
  await watchBar();
  await page.waitForSelector('#job-progress[aria-valuenow="100"]');
  await page.waitForSelector(`li.job-row[data-id="${id}"] .progress[aria-valuenow="100"]`);
  await page.waitForSelector('#job-status[data-status="succeeded"]');
  step(`progress reached 100 % (${(await barValues()).join(' → ')})`);

  await page.waitForFunction(() => {
    const img = document.querySelector('#figures img[data-kind="portrait"]');
    return img && img.complete && img.naturalWidth > 0;
  });
  step('the phase portrait loaded');
  await page.waitForFunction(() => [...document.querySelectorAll('#figures img')]
    .every((img) => img.complete && img.naturalWidth > 0));
  const diagnostics = await page.textContent('#diagnostics');
  if (!/Uniformity/.test(diagnostics) || !/Energy balance/.test(diagnostics)) {
    throw new Error(`diagnostics missing: ${diagnostics}`);
  }
  const downloads = await page.$$eval('#downloads a', (links) => links.map((a) => a.getAttribute('href')));
  if (!downloads.some((href) => href.includes('format=csv&table=series'))) {
    throw new Error(`no CSV download among ${downloads.join(', ')}`);
  }
  step('diagnostics and downloads are shown');

  if (screenshot) {
    await page.evaluate(() => document.querySelector('#detail').scrollTo(0, 0));
    // Transitions end (the bars' width) before the picture is taken.
    await page.screenshot({ path: screenshot, animations: 'disabled' });
    step(`screenshot saved to ${screenshot}`);
  }
  // The chaos indicators beside L: the Lorenz spectrum, K and permutation
  // entropy in the diagnostics, the running estimates as a figure.
  const lorenz = await submit('indicators-lorenz-spectrum');
  await page.waitForSelector(`li.job-row[data-id="${lorenz}"][data-status="succeeded"]`);
  await page.waitForSelector('#job-status[data-status="succeeded"]');
  await page.waitForFunction(() => {
    const img = document.querySelector('#figures img[data-kind="convergence"]');
    return img && img.complete && img.naturalWidth > 0;
  });
  const indicators = await page.textContent('#diagnostics');
  for (const card of ['Lyapunov exponents', '0-1 test', 'Permutation entropy']) {
    if (!indicators.includes(card)) throw new Error(`no ${card} card in: ${indicators}`);
  }
  const tables = await page.$$eval('#downloads a', (links) => links.map((a) => a.getAttribute('href')));
  if (!tables.some((href) => href.includes('table=convergence'))) {
    throw new Error(`no convergence CSV among ${tables.join(', ')}`);
  }
  step('the Lorenz spectrum shows its exponents, K, entropy and running estimates');

}

// A token of scope `read`: the jobs of others are listed with who
// submitted them, but the page offers no form and no button, and the
// server refuses the change the page does not offer.
async function readOnlyChecks(page) {
  const other = process.env.OTHER_JOB;
  if (!other) throw new Error('set OTHER_JOB to a running job another token submitted');
  await page.waitForSelector(`li.job-row[data-id="${other}"]`);
  if (await page.isVisible('#submit-form')) throw new Error('a read token is offered the submission form');
  await page.click(`li.job-row[data-id="${other}"] a`);
  await page.waitForFunction(() => /Submitted by/.test(document.getElementById('job-meta').textContent));
  const meta = await page.textContent('#job-meta');
  if (!meta.includes(process.env.OTHER_NAME || '')) throw new Error(`the job page does not say who submitted it: ${meta}`);
  const buttons = await page.$$eval('li.job-row button, .job-actions button', (found) => found.length);
  if (buttons) throw new Error(`a read token is offered ${buttons} action buttons`);
  step('a read token sees the jobs and who submitted them, and no form or button');
  expectForbidden = true;
  const status = await page.evaluate(async ([id, bearer]) => (await fetch(`/v1/jobs/${id}/cancel`, {
    method: 'POST',
    headers: { Authorization: `Bearer ${bearer}`, 'Content-Type': 'application/json' },
  })).status, [other, token]);
  expectForbidden = false;
  if (status !== 403) throw new Error(`a read token's cancel got ${status}`);
  step('and the server refuses its cancel (403)');
}
