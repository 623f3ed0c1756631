// The chaoslab dashboard: plain JavaScript, no build step, no dependencies.
//
// State lives in one object; the job list comes from GET /v1/jobs and is
// kept current by the server-sent events of GET /v1/events, read with
// fetch (not EventSource) so that a bearer token goes in the
// Authorization header, never in a URL. Reconnects resume with
// Last-Event-ID, so a dropped connection loses nothing. A job's page shows
// its figures (GET /v1/jobs/{id}/plot) and the diagnostics of its result.
// The fleet (GET /v1/workers: every serve and worker process that computes,
// and the shards each runs now) is polled, as it has no events.
// Nothing here loads from another origin, and the page's content security
// policy forbids inline script: every element is built with the DOM API.
'use strict';

const TOKEN_KEY = 'chaoslab-token';
const LABELS_KEY = 'chaoslab-labels';
const RESULTS_KEPT = 4;
const FLEET_POLL_MS = 3000;

const state = {
  token: sessionStorage.getItem(TOKEN_KEY),
  jobs: new Map(),
  rows: new Map(),
  selected: null,
  // The job whose figures are on the page.
  rendered: null,
  results: new Map(),
  stream: null,
  lastEventId: null,
  blobUrls: [],
  labels: JSON.parse(sessionStorage.getItem(LABELS_KEY) || '{}'),
  fleet: [],
  // Who the token is (GET /v1/whoami): the page offers only what it may do.
  caller: { name: null, scope: 'admin' },
};

const FINISHED = new Set(['succeeded', 'failed', 'cancelled']);

const PLOT_TITLES = {
  portrait: 'Phase portrait',
  series: 'Time series',
  bifurcation: 'Bifurcation diagram',
  uniformity: 'Uniformity L against the parameter',
  heatmap: 'Uniformity L map',
  convergence: 'Convergence',
  indicators: 'L beside the chaos indicators',
};

const KIND_TITLES = {
  simulate: 'Simulation',
  sweep: 'Parameter sweep',
  optimize: 'Particle-swarm optimisation',
  analyze: 'Analysis',
};

const $ = (id) => document.getElementById(id);

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key === 'class') node.className = value;
    else if (key === 'text') node.textContent = value;
    else if (key.startsWith('on')) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value === true ? '' : String(value));
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

// Replaces a node's children, skipping the absent ones.
function fill(node, ...children) {
  node.replaceChildren(...children.flat().filter((c) => c !== null && c !== undefined && c !== false));
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

// ---------------------------------------------------------------- formatting

function fmtNumber(x) {
  if (typeof x !== 'number' || !Number.isFinite(x)) return String(x);
  if (Number.isInteger(x) && Math.abs(x) < 1e15) return x.toLocaleString('en-US');
  const a = Math.abs(x);
  if (a !== 0 && (a < 1e-3 || a >= 1e6)) return x.toExponential(3);
  return String(Number(x.toPrecision(6)));
}

function fmtSeconds(s) {
  if (typeof s !== 'number' || !Number.isFinite(s)) return '–';
  if (s < 1) return `${Math.round(s * 1000)} ms`;
  if (s < 60) return `${s.toFixed(s < 10 ? 2 : 1)} s`;
  const m = Math.floor(s / 60);
  return `${m} min ${Math.round(s - 60 * m)} s`;
}

function fmtTime(iso) {
  if (!iso) return '–';
  const d = new Date(iso);
  const sameDay = d.toDateString() === new Date().toDateString();
  const time = d.toLocaleTimeString([], { hour: '2-digit', minute: '2-digit', second: '2-digit' });
  return sameDay ? time : `${d.toLocaleDateString()} ${time}`;
}

const shortId = (id) => id.slice(-8);

function percent(job) {
  const { done, total } = job.progress || {};
  if (job.status === 'succeeded') return 100;
  if (!total) return 0;
  return Math.max(0, Math.min(100, Math.floor((100 * done) / total)));
}

// A diagnostics key as a label, its unit suffix spelled out.
function label(key) {
  const units = [['_m_per_s', ' (m/s)'], ['_rad', ' (rad)'], ['_j', ' (J)'], ['_m', ' (m)'], ['_s', ' (s)']];
  for (const [suffix, unit] of units) {
    if (key.endsWith(suffix)) return key.slice(0, -suffix.length).replaceAll('_', ' ') + unit;
  }
  return key.replaceAll('_', ' ');
}

// ----------------------------------------------------------------------- API

class Unauthorized extends Error {}

class ProblemError extends Error {
  constructor(status, problem) {
    super((problem && (problem.detail || problem.title)) || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

async function api(path, options = {}) {
  const headers = new Headers(options.headers || {});
  if (state.token) headers.set('Authorization', `Bearer ${state.token}`);
  const response = await fetch(path, { ...options, headers });
  if (response.status === 401) {
    askToken(state.token ? 'That token was refused.' : null);
    throw new Unauthorized('a token is needed');
  }
  return response;
}

async function apiJson(path, options) {
  const response = await api(path, options);
  const body = await response.json().catch(() => null);
  if (!response.ok) throw new ProblemError(response.status, body);
  return body;
}

// Points an <img> (or a download) at an API URL: directly without a token,
// through a blob URL with one (an <img> cannot send headers).
async function blobUrl(url) {
  const response = await api(url);
  if (!response.ok) {
    throw new ProblemError(response.status, await response.json().catch(() => null));
  }
  const href = URL.createObjectURL(await response.blob());
  state.blobUrls.push(href);
  return href;
}

function releaseBlobs() {
  for (const href of state.blobUrls) URL.revokeObjectURL(href);
  state.blobUrls = [];
}

// -------------------------------------------------------------------- token

function askToken(message) {
  const dialog = $('token-dialog');
  const error = $('token-error');
  error.hidden = !message;
  error.textContent = message || '';
  setConnection('offline', 'token needed');
  if (!dialog.open) dialog.showModal();
  $('token').focus();
}

function useToken(event) {
  event.preventDefault();
  const value = $('token').value.trim();
  if (!value) return;
  state.token = value;
  sessionStorage.setItem(TOKEN_KEY, value);
  $('token-dialog').close();
  $('token').value = '';
  start();
}

function forgetToken() {
  sessionStorage.removeItem(TOKEN_KEY);
  state.token = null;
  location.reload();
}

// ------------------------------------------------------------- live events

function setConnection(mode, text) {
  const node = $('connection');
  node.dataset.state = mode;
  node.querySelector('.label').textContent = text || mode;
}

// Reads a text/event-stream body, calling onEvent for each event with data.
async function readEvents(body, onEvent) {
  const reader = body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = '';
  let type = 'message';
  let data = [];
  let id = null;
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value;
    let end;
    while ((end = buffer.indexOf('\n')) >= 0) {
      const line = buffer.slice(0, end).replace(/\r$/, '');
      buffer = buffer.slice(end + 1);
      if (line === '') {
        if (data.length) onEvent({ type, data: data.join('\n'), id });
        type = 'message';
        data = [];
        id = null;
        continue;
      }
      if (line.startsWith(':')) continue;
      const colon = line.indexOf(':');
      const field = colon < 0 ? line : line.slice(0, colon);
      const text = colon < 0 ? '' : line.slice(colon + 1).replace(/^ /, '');
      if (field === 'event') type = text;
      else if (field === 'data') data.push(text);
      else if (field === 'id') {
        id = text;
        state.lastEventId = text;
      }
    }
  }
}

function openStream() {
  const controller = new AbortController();
  state.stream = controller;
  (async () => {
    let delay = 1000;
    while (!controller.signal.aborted) {
      try {
        const headers = { Accept: 'text/event-stream' };
        if (state.lastEventId) headers['Last-Event-ID'] = state.lastEventId;
        const response = await api('/v1/events', {
          headers,
          cache: 'no-store',
          signal: controller.signal,
        });
        if (!response.ok || !response.body) throw new Error(`HTTP ${response.status}`);
        setConnection('live');
        delay = 1000;
        await readEvents(response.body, handleEvent);
      } catch (error) {
        if (controller.signal.aborted || error instanceof Unauthorized) return;
      }
      setConnection('reconnecting');
      await sleep(delay);
      delay = Math.min(2 * delay, 15000);
    }
  })();
}

// Which of two views of a job is newer. A view's version is [event id,
// sequence]: an event's is [its id, 0]; a fetched resource's is [the last
// event id received when its request was sent, a counter of requests]. A
// request sent after an event reflects it (events are published after the
// store commits), and of two requests sent between the same events the
// later one answers later; an older view never undoes a newer status.
let requests = 0;
const stamp = () => [Number(state.lastEventId) || 0, ++requests];
const newer = (a, b) => a[0] > b[0] || (a[0] === b[0] && a[1] > b[1]);

function merge(fresh, issued) {
  const old = state.jobs.get(fresh.id);
  if (old && old.version && newer(old.version, issued)) {
    const { status, progress, attempts, version } = old;
    Object.assign(old, fresh, { status, progress, attempts, version });
    return old;
  }
  fresh.version = issued;
  state.jobs.set(fresh.id, fresh);
  return fresh;
}

function handleEvent(event) {
  let data;
  try {
    data = JSON.parse(event.data);
  } catch {
    return;
  }
  if (event.type === 'resync') {
    loadJobs();
    return;
  }
  const job = state.jobs.get(data.id);
  if (!job) {
    refreshJob(data.id);
    return;
  }
  if (event.id) job.version = [Number(event.id), 0];
  if (event.type === 'progress') {
    // Only a running attempt reports progress.
    job.status = 'running';
    job.progress = { done: data.done, total: data.total };
  } else if (event.type === 'status' || event.type === 'final') {
    job.status = data.status;
    if (data.attempt) job.attempts = data.attempt;
    if (typeof data.done === 'number') job.progress = { done: data.done, total: data.total };
  }
  updateJob(job);
  // The resource says more once it is final (timing, error).
  if (event.type === 'final') refreshJob(data.id);
}

// -------------------------------------------------------------------- jobs

async function loadJobs() {
  const issued = stamp();
  const list = await apiJson('/v1/jobs?page_size=100');
  for (const job of list.jobs) merge(job, issued);
  renderJobs();
}

async function refreshJob(id) {
  const issued = stamp();
  try {
    const job = merge(await apiJson(`/v1/jobs/${id}`), issued);
    if (!state.rows.has(id)) renderJobs();
    else updateJob(job);
  } catch (error) {
    if (error instanceof ProblemError && error.status === 404) {
      state.jobs.delete(id);
      renderJobs();
    }
  }
}

function ordered() {
  return [...state.jobs.values()].sort((a, b) =>
    a.created_at < b.created_at ? 1 : a.created_at > b.created_at ? -1 : a.id < b.id ? 1 : -1);
}

function jobLabel(job) {
  return state.labels[job.id] || KIND_TITLES[job.kind] || job.kind;
}

function progressBar(job, large) {
  const node = el('div', {
    class: `progress${large ? ' large' : ''}`,
    role: 'progressbar',
    'aria-valuemin': 0,
    'aria-valuemax': 100,
  }, el('div', { class: 'bar' }));
  setProgress(node, job);
  return node;
}

function setProgress(node, job) {
  const value = percent(job);
  node.setAttribute('aria-valuenow', value);
  node.dataset.status = job.status;
  node.querySelector('.bar').style.width = `${value}%`;
}

function badge(status) {
  return el('span', { class: 'badge', 'data-status': status, text: status });
}

// Whether this page's token may cancel or delete `job`: an admin any job,
// a submitter its own, a reader none.
function mayChange(job) {
  const { name, scope } = state.caller;
  return scope === 'admin' || (scope === 'submit' && name !== null && job.submitted_by === name);
}

function cancelButton(job, text) {
  if (!mayChange(job)) return null;
  return el('button', {
    class: text ? 'danger' : 'icon danger',
    type: 'button',
    title: 'Cancel this job',
    'aria-label': 'Cancel this job',
    text: text || '×',
    onclick: (event) => {
      event.preventDefault();
      event.stopPropagation();
      cancelJob(job.id);
    },
  });
}

function jobRow(job) {
  const row = el('li', { class: 'job-row', 'data-id': job.id, 'data-status': job.status },
    el('a', { href: `#/jobs/${job.id}`, class: 'job-link' },
      el('div', { class: 'row-top' },
        el('span', { class: 'row-label', text: jobLabel(job) }),
        badge(job.status)),
      progressBar(job, false),
      el('div', { class: 'row-bottom' },
        el('code', { text: `…${shortId(job.id)}`, title: job.id }),
        job.submitted_by ? el('span', { class: 'row-owner', text: job.submitted_by }) : null,
        el('span', { class: 'row-percent', text: `${percent(job)}%` }),
        el('time', { datetime: job.created_at, text: fmtTime(job.created_at) }))),
    FINISHED.has(job.status) ? null : cancelButton(job));
  row.classList.toggle('selected', job.id === state.selected);
  return row;
}

function renderJobs() {
  const list = $('jobs');
  const jobs = ordered();
  state.rows.clear();
  list.replaceChildren(...jobs.map((job) => {
    const row = jobRow(job);
    state.rows.set(job.id, row);
    return row;
  }));
  $('jobs-empty').hidden = jobs.length > 0;
  const running = jobs.filter((j) => j.status === 'running').length;
  $('job-count').textContent = jobs.length
    ? `${jobs.length} shown${running ? ` · ${running} running` : ''}`
    : '';
  if (state.selected && state.jobs.has(state.selected)) renderDetail();
}

function updateJob(job) {
  const row = state.rows.get(job.id);
  if (row) {
    const fresh = jobRow(job);
    row.replaceWith(fresh);
    state.rows.set(job.id, fresh);
  }
  const running = [...state.jobs.values()].filter((j) => j.status === 'running').length;
  $('job-count').textContent = `${state.jobs.size} shown${running ? ` · ${running} running` : ''}`;
  if (job.id === state.selected) renderDetail();
}

async function cancelJob(id) {
  const issued = stamp();
  try {
    // A POST must say it is not a cross-site form (the server's rule).
    const job = merge(await apiJson(`/v1/jobs/${id}/cancel`, {
      method: 'POST',
      headers: { 'X-Requested-With': 'chaoslab-dashboard' },
    }), issued);
    updateJob(job);
  } catch (error) {
    if (!(error instanceof Unauthorized)) refreshJob(id);
  }
}

// ------------------------------------------------------------------- submit

function examples() {
  try {
    return JSON.parse($('examples').textContent);
  } catch {
    return [];
  }
}

function exampleTitle(example) {
  try {
    const spec = JSON.parse(example.spec);
    const model = (spec.model || (spec.base && spec.base.model) || {}).type;
    return `${example.name} (${spec.kind}${model ? `, ${model.replace('_', '-')}` : ''})`;
  } catch {
    return example.name;
  }
}

function setupForm() {
  const select = $('example');
  const list = examples();
  select.replaceChildren(...list.map((e) => el('option', { value: e.name, text: exampleTitle(e) })));
  const fillSpec = () => {
    const chosen = list.find((e) => e.name === select.value);
    if (chosen) $('spec').value = chosen.spec.trim();
    showSubmitErrors(null);
  };
  select.addEventListener('change', fillSpec);
  fillSpec();
  $('submit-form').addEventListener('submit', submitJob);
}

function showSubmitErrors(problem, extra) {
  const box = $('submit-errors');
  if (!problem && !extra) {
    box.hidden = true;
    box.replaceChildren();
    return;
  }
  const items = ((problem && problem.errors) || []).map((e) =>
    el('li', {}, el('code', { text: e.pointer || '/' }), ` ${e.reason}`));
  fill(box,
    el('strong', { text: extra || (problem && problem.title) || 'The job was refused' }),
    problem && problem.detail && !items.length ? el('p', { text: problem.detail }) : null,
    items.length ? el('ul', {}, items) : null);
  box.hidden = false;
}

async function submitJob(event) {
  event.preventDefault();
  const text = $('spec').value;
  try {
    JSON.parse(text);
  } catch (error) {
    showSubmitErrors(null, `Not valid JSON: ${error.message}`);
    return;
  }
  const button = $('submit');
  button.disabled = true;
  const issued = stamp();
  try {
    const response = await api('/v1/jobs', {
      method: 'POST',
      headers: { 'Content-Type': 'application/json' },
      body: text,
    });
    const body = await response.json().catch(() => null);
    if (!response.ok) {
      showSubmitErrors(body);
      return;
    }
    showSubmitErrors(null);
    const chosen = examples().find((e) => e.name === $('example').value);
    if (chosen && chosen.spec.trim() === text.trim()) {
      state.labels[body.id] = chosen.name;
      sessionStorage.setItem(LABELS_KEY, JSON.stringify(state.labels));
    }
    merge(body, issued);
    renderJobs();
    location.hash = `#/jobs/${body.id}`;
  } catch (error) {
    if (!(error instanceof Unauthorized)) showSubmitErrors(null, `Submitting failed: ${error.message}`);
  } finally {
    button.disabled = false;
  }
}

// ------------------------------------------------------------------ detail

// The plots and tables a result has, in the server's order (plot::available
// and export::tables): the main one first.
function plotKinds(result) {
  switch (result.kind) {
    case 'simulate':
      return hasRunningEstimates(result) ? ['portrait', 'series', 'convergence'] : ['portrait', 'series'];
    case 'sweep': {
      const kinds = [];
      if ((result.axes || []).length >= 2) kinds.push('heatmap');
      if (result.bifurcation) kinds.push('bifurcation');
      kinds.push('uniformity');
      if (result.indicators) kinds.push('indicators');
      return kinds;
    }
    case 'optimize':
      return ['convergence', 'portrait'];
    case 'analyze':
      return result.portrait ? ['portrait'] : [];
    default:
      return [];
  }
}

function hasRunningEstimates(result) {
  const lyapunov = (result.indicators || {}).lyapunov;
  return Boolean(lyapunov && lyapunov.convergence);
}

function csvTables(result) {
  switch (result.kind) {
    case 'simulate':
      return hasRunningEstimates(result) ? ['series', 'portrait', 'convergence'] : ['series', 'portrait'];
    case 'sweep':
      return result.bifurcation ? ['grid', 'bifurcation'] : ['grid'];
    case 'optimize':
      return ['history', 'evaluations', 'portrait'];
    case 'analyze':
      return result.portrait ? ['portrait'] : [];
    default:
      return [];
  }
}

function route() {
  const match = location.hash.match(/^#\/jobs\/([0-9a-fA-F-]{36})$/);
  const id = match ? match[1].toLowerCase() : null;
  if (id !== state.selected) {
    releaseBlobs();
    state.selected = id;
    state.rendered = null;
  }
  for (const [rowId, row] of state.rows) row.classList.toggle('selected', rowId === id);
  $('welcome').hidden = Boolean(id);
  $('job').hidden = !id;
  if (!id) return;
  if (state.jobs.has(id)) renderDetail();
  else refreshJob(id).then(() => renderDetail());
}

function metaItem(term, value) {
  return [el('div', {}, el('dt', { text: term }), el('dd', {}, value))];
}

function renderDetail() {
  const job = state.jobs.get(state.selected);
  if (!job) return;
  $('job-kind').textContent = jobLabel(job);
  const status = $('job-status');
  status.textContent = job.status;
  status.dataset.status = job.status;
  $('job-id').textContent = `${job.kind} · ${job.id}`;
  const actions = document.querySelector('.job-actions');
  fill(actions, FINISHED.has(job.status) ? null : cancelButton(job, 'Cancel job'));
  setProgress($('job-progress'), job);
  const { done = 0, total = 0 } = job.progress || {};
  $('job-progress-text').textContent = `${fmtNumber(job.status === 'succeeded' ? total : done)} of ${fmtNumber(total)} work units · ${percent(job)}%`;
  $('job-eta').textContent = job.status === 'running' && job.started_at
    ? `running for ${fmtSeconds((Date.now() - Date.parse(job.started_at)) / 1000)}` : '';

  const meta = [
    ...metaItem('Created', fmtTime(job.created_at)),
    ...metaItem('Started', fmtTime(job.started_at)),
    ...metaItem('Finished', fmtTime(job.finished_at)),
    ...metaItem('Attempts', String(job.attempts)),
    ...metaItem('Submitted by', job.submitted_by || '(no token)'),
  ];
  if (job.timing) {
    meta.push(...metaItem('Compute time', fmtSeconds(job.timing.wall_time_seconds)));
    meta.push(...metaItem('Queued for', fmtSeconds(job.timing.queued_seconds)));
  }
  if (job.checkpoint) {
    meta.push(...metaItem('Sweep points', `${job.checkpoint.points_computed} computed, ${job.checkpoint.points_restored} restored`));
  }
  if (job.shards) {
    meta.push(...metaItem('Shards', `${fmtNumber(job.shards.done)} of ${fmtNumber(job.shards.total)} done`));
    const ran = Object.entries(job.shards.workers || {});
    if (ran.length) {
      meta.push(...metaItem('Run by', el('span', { class: 'ran-by' },
        ran.map(([name, count]) => el('span', { class: 'chip', title: `${count} shard(s)` }, `${name} × ${count}`)))));
    }
  }
  meta.push(...metaItem('Spec hash', el('code', { text: job.spec_hash.slice(0, 12), title: job.spec_hash })));
  $('job-meta').replaceChildren(...meta);

  const problem = $('job-error');
  if (job.error) {
    fill(problem,
      el('strong', { text: job.error.title }),
      el('p', { text: job.error.detail }),
      (job.error.errors || []).length
        ? el('ul', {}, job.error.errors.map((e) => el('li', {}, el('code', { text: e.pointer }), ` ${e.reason}`)))
        : null);
    problem.hidden = false;
  } else if (job.status === 'cancelled') {
    problem.replaceChildren(el('strong', { text: 'Cancelled' }), el('p', { text: 'This job was cancelled before it finished.' }));
    problem.hidden = false;
  } else {
    problem.hidden = true;
  }

  const ready = job.status === 'succeeded';
  if (!ready) {
    $('job-figures').hidden = true;
    $('job-diagnostics').hidden = true;
    $('job-downloads').hidden = true;
    state.rendered = null;
    return;
  }
  if (state.rendered === job.id) return;
  state.rendered = job.id;
  loadResult(job.id);
}

async function loadResult(id) {
  let result = state.results.get(id);
  if (!result) {
    try {
      result = await apiJson(`/v1/jobs/${id}/result`);
    } catch (error) {
      if (state.selected === id) {
        $('job-error').replaceChildren(el('strong', { text: 'The result could not be read' }), el('p', { text: error.message }));
        $('job-error').hidden = false;
      }
      state.rendered = null;
      return;
    }
    state.results.set(id, result);
    while (state.results.size > RESULTS_KEPT) state.results.delete(state.results.keys().next().value);
  }
  if (state.selected !== id) return;
  renderFigures(id, result);
  renderDiagnostics(result);
  renderDownloads(id, result);
}

function plotUrl(id, kind, format, extra = '') {
  return `/v1/jobs/${id}/plot?kind=${kind}&format=${format}${extra}`;
}

function renderFigures(id, result) {
  const kinds = plotKinds(result);
  const grid = $('figures');
  grid.replaceChildren(...kinds.map((kind) => {
    // A time series gets one panel per observable: give it the height.
    const panels = kind === 'series' ? Math.max(1, (result.series || []).length - 1) : 1;
    const height = kind === 'series' ? Math.min(1600, Math.max(600, 170 * panels)) : 600;
    const size = `&width=800&height=${height}`;
    const img = el('img', { alt: PLOT_TITLES[kind] || kind, 'data-kind': kind, width: 800, height });
    const frame = el('div', { class: 'figure-frame loading' }, img);
    img.addEventListener('load', () => frame.classList.remove('loading'));
    img.addEventListener('error', () => showPlotProblem(frame, plotUrl(id, kind, 'svg', size)));
    const url = plotUrl(id, kind, 'svg', size);
    if (state.token) {
      blobUrl(url).then((href) => { img.src = href; }).catch((error) => {
        frame.classList.remove('loading');
        frame.replaceChildren(el('p', { class: 'figure-error', text: error.message }));
      });
    } else {
      img.src = url;
    }
    return el('figure', { class: 'figure-card' },
      frame,
      el('figcaption', {},
        el('span', { text: PLOT_TITLES[kind] || kind }),
        el('span', { class: 'figure-links' },
          downloadLink('SVG', url, `${id}-${kind}.svg`),
          downloadLink('PNG', plotUrl(id, kind, 'png', `&width=1600&height=${2 * height}`), `${id}-${kind}.png`))));
  }));
  $('job-figures').hidden = kinds.length === 0;
}

async function showPlotProblem(frame, url) {
  frame.classList.remove('loading');
  let message = 'The figure could not be drawn.';
  try {
    const response = await api(url);
    const body = await response.json().catch(() => null);
    if (body && body.detail) message = body.detail;
  } catch {
    // keep the generic message
  }
  frame.replaceChildren(el('p', { class: 'figure-error', text: message }));
}

function downloadLink(text, url, filename) {
  const link = el('a', { href: url, download: filename, class: 'download', text });
  if (state.token) {
    link.addEventListener('click', async (event) => {
      event.preventDefault();
      try {
        const href = await blobUrl(url);
        const temp = el('a', { href, download: filename });
        document.body.append(temp);
        temp.click();
        temp.remove();
      } catch (error) {
        if (!(error instanceof Unauthorized)) alert(`Download failed: ${error.message}`);
      }
    });
  }
  return link;
}

// Flattens an object of numbers (and nested objects) into [label, value] rows.
function rows(object, prefix = '') {
  const out = [];
  for (const [key, value] of Object.entries(object || {})) {
    if (value === null || value === undefined) continue;
    if (Array.isArray(value)) {
      if (value.length <= 4 && value.every((v) => typeof v === 'number')) {
        out.push([prefix + label(key), value.map(fmtNumber).join(', ')]);
      }
    } else if (typeof value === 'object') {
      out.push(...rows(value, `${prefix}${label(key)} › `));
    } else {
      out.push([prefix + label(key), typeof value === 'number' ? fmtNumber(value) : String(value)]);
    }
  }
  return out;
}

function diagCard(title, entries, highlight) {
  return el('section', { class: 'diag-card' },
    el('h3', { text: title }),
    highlight ? el('div', { class: 'diag-highlight' }, el('span', { text: highlight[0] }), el('strong', { text: highlight[1] })) : null,
    el('dl', {}, entries.flatMap(([k, v]) => [el('dt', { text: k }), el('dd', { text: v })])));
}

// The chaos indicators beside L: the exponents with their unit, K, the
// permutation entropy, and how each was computed.
function indicatorCards(indicators) {
  const cards = [];
  if (!indicators) return cards;
  const { lyapunov, zero_one: zeroOne, permutation_entropy: entropy } = indicators;
  if (lyapunov) {
    const { exponents, unit, convergence, ...rest } = lyapunov;
    const list = (exponents || []).map(fmtNumber).join(', ');
    cards.push(diagCard('Lyapunov exponents', [[`exponents (${unit})`, list]].concat(rows(rest)),
      exponents && exponents.length ? [`largest (${unit})`, fmtNumber(exponents[0])] : null));
  }
  if (zeroOne) {
    const { K, ...rest } = zeroOne;
    cards.push(diagCard('0-1 test', rows(rest), ['K', fmtNumber(K)]));
  }
  if (entropy) {
    const { value, ...rest } = entropy;
    cards.push(diagCard('Permutation entropy', rows(rest), ['normalised', fmtNumber(value)]));
  }
  return cards;
}

// min … max of a sweep's indicator grid (the largest exponent per point).
function gridRange(values) {
  const numbers = (values || []).map((v) => (Array.isArray(v) ? v[0] : v)).filter((x) => typeof x === 'number');
  if (!numbers.length) return null;
  return `${fmtNumber(Math.min(...numbers))} … ${fmtNumber(Math.max(...numbers))}`;
}

function renderDiagnostics(result) {
  const cards = [];
  const uniformity = (u) => {
    const { L, ...rest } = u || {};
    return diagCard('Uniformity', rows(rest), typeof L === 'number' ? ['L', fmtNumber(L)] : null);
  };
  if (result.kind === 'simulate') {
    cards.push(uniformity(result.uniformity));
    cards.push(...indicatorCards(result.indicators));
    const { constraints, energy, ...steps } = result.diagnostics || {};
    cards.push(diagCard('Integration', rows(steps)));
    if (energy) cards.push(diagCard('Energy balance', rows(energy)));
    if (constraints) cards.push(diagCard('Constraints', rows(constraints)));
  } else if (result.kind === 'sweep') {
    const values = (result.L || []).filter((x) => typeof x === 'number');
    const summary = [
      ['model', result.model],
      ['grid points', fmtNumber((result.points || []).length)],
      ['failed points', fmtNumber(result.failed || 0)],
      ...(result.axes || []).map((a) => [`${a.param} (${a.unit})`, `${fmtNumber(a.values[0])} … ${fmtNumber(a.values[a.values.length - 1])}, ${a.values.length} values`]),
    ];
    const stats = values.length ? [
      ['L min', fmtNumber(Math.min(...values))],
      ['L max', fmtNumber(Math.max(...values))],
      ['L mean', fmtNumber(values.reduce((s, x) => s + x, 0) / values.length)],
    ] : [];
    cards.push(diagCard('Sweep', summary.concat(stats)));
    const grids = result.indicators;
    if (grids) {
      const first = (result.points || []).find((p) => p.indicators && p.indicators.lyapunov);
      const unit = first ? first.indicators.lyapunov.unit : '';
      const entries = [
        [`largest exponent (${unit})`, gridRange(grids.lyapunov)],
        ['K', gridRange(grids.zero_one)],
        ['permutation entropy', gridRange(grids.permutation_entropy)],
      ].filter(([, v]) => v !== null);
      cards.push(diagCard('Chaos indicators (min … max)', entries));
    }
  } else if (result.kind === 'optimize') {
    const best = result.best || {};
    const params = Object.entries(best.params || {}).map(([k, v]) => [k, fmtNumber(v)]);
    cards.push(diagCard('Best point', params.concat([
      ['goal', result.goal],
      ['iteration', fmtNumber(best.iteration)],
      ['particle', fmtNumber(best.particle)],
    ]), result.objective && typeof best.value === 'number'
      ? [result.objective.indicator, fmtNumber(best.value)]
      : (typeof best.L === 'number' ? ['L', fmtNumber(best.L)] : null)));
    cards.push(...indicatorCards(best.indicators));
    cards.push(diagCard('Swarm', rows(result.swarm)));
    if (best.diagnostics) cards.push(diagCard('Integration (best)', rows(best.diagnostics)));
  } else if (result.kind === 'analyze') {
    cards.push(uniformity(result.uniformity));
    if (result.velocity && result.velocity.estimator) {
      cards.push(diagCard('Velocity estimate', rows(result.velocity.estimator)));
    }
    cards.push(...indicatorCards(result.indicators));
  }
  $('diagnostics').replaceChildren(...cards);
  $('job-diagnostics').hidden = cards.length === 0;
}

function renderDownloads(id, result) {
  const links = [downloadLink('Result (JSON)', `/v1/jobs/${id}/result`, `${id}.json`)];
  for (const table of csvTables(result)) {
    links.push(downloadLink(`${table} (CSV)`, `/v1/jobs/${id}/result?format=csv&table=${table}`, `${id}-${table}.csv`));
  }
  $('downloads').replaceChildren(...links);
  $('job-downloads').hidden = false;
}

// -------------------------------------------------------------------- fleet

function fmtAgo(iso) {
  if (!iso) return '–';
  const s = Math.max(0, (Date.now() - Date.parse(iso)) / 1000);
  return s < 1 ? 'just now' : `${fmtSeconds(s)} ago`;
}

function shardItem(shard) {
  const { first = 0, count = 0 } = shard.units || {};
  // A sweep's units are its points, a swarm's one generation's evaluations.
  const what = shard.kind === 'units' && count
    ? `units ${fmtNumber(first)}–${fmtNumber(first + count - 1)}` : shard.kind;
  return el('li', { class: 'shard' },
    el('a', { href: `#/jobs/${shard.job}`, title: shard.job, text: `…${shortId(shard.job)}` }),
    ` #${shard.shard} ${what} · ${fmtNumber(shard.done)}/${fmtNumber(count)}`);
}

function workerRow(worker) {
  const shards = worker.current_shards || [];
  return el('li', { class: 'worker-row', 'data-name': worker.name, 'data-role': worker.role },
    el('div', { class: 'row-top' },
      el('span', { class: 'row-label', text: worker.name }),
      el('span', { class: 'badge', 'data-role': worker.role, text: worker.role })),
    el('div', { class: 'row-bottom muted' },
      el('span', { text: `${worker.host} · pid ${worker.pid} · ${worker.threads} thread${worker.threads === 1 ? '' : 's'}` }),
      el('span', { text: `${fmtNumber(worker.points_done)} done` }),
      el('time', { datetime: worker.last_heartbeat, title: `last heartbeat ${worker.last_heartbeat}`, text: fmtAgo(worker.last_heartbeat) })),
    shards.length ? el('ul', { class: 'shards' }, shards.map(shardItem)) : el('div', { class: 'idle muted', text: 'idle' }));
}

function renderFleet() {
  const workers = state.fleet;
  $('fleet').replaceChildren(...workers.map(workerRow));
  $('fleet-empty').hidden = workers.length > 0;
  const busy = workers.filter((w) => (w.current_shards || []).length > 0).length;
  const threads = workers.reduce((sum, w) => sum + w.threads, 0);
  $('fleet-count').textContent = workers.length
    ? `${workers.length} process${workers.length === 1 ? '' : 'es'} · ${threads} threads · ${busy} busy`
    : '';
}

async function pollFleet() {
  for (;;) {
    try {
      const fleet = await apiJson('/v1/workers');
      state.fleet = fleet.workers;
      renderFleet();
    } catch (error) {
      // A token prompt or an unreachable server: the job list says so.
      if (error instanceof Unauthorized) return;
    }
    await sleep(FLEET_POLL_MS);
  }
}

// -------------------------------------------------------------------- start

// Learns what the token may do, and shows only that: no submission form
// for a token that may only read.
async function loadCaller() {
  state.caller = await apiJson('/v1/whoami');
  $('new-job').hidden = state.caller.scope === 'read';
}

async function start() {
  if (state.stream) state.stream.abort();
  state.lastEventId = null;
  setConnection('connecting');
  $('sign-out').hidden = !state.token;
  try {
    await loadCaller();
  } catch (error) {
    if (error instanceof Unauthorized) return;
  }
  // Subscribe first: the list fetched after it misses nothing.
  openStream();
  try {
    await loadJobs();
  } catch (error) {
    if (error instanceof Unauthorized) {
      if (state.stream) state.stream.abort();
      return;
    }
    setConnection('offline', 'server unreachable');
  }
  if (!state.fleetPolling) {
    state.fleetPolling = true;
    pollFleet().finally(() => { state.fleetPolling = false; });
  }
  route();
}

function tick() {
  const job = state.jobs.get(state.selected);
  if (job && job.status === 'running' && job.started_at) {
    $('job-eta').textContent = `running for ${fmtSeconds((Date.now() - Date.parse(job.started_at)) / 1000)}`;
  }
}

document.addEventListener('DOMContentLoaded', () => {
  setupForm();
  $('token-form').addEventListener('submit', useToken);
  $('sign-out').addEventListener('click', forgetToken);
  window.addEventListener('hashchange', route);
  setInterval(tick, 1000);
  start();
});
