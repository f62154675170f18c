// The codemerge dashboard. Everything on the page comes from the JSON API (api/openapi.yaml)
// and /metrics, read with the operator's bearer token (kept in this tab's sessionStorage), and
// is read again every few seconds. Two views, chosen by the URL's hash: `#/` (the server and
// every codebook) and `#/codebook/NAME` (one codebook: its stats, leverage plot, entries,
// configuration and downloads). No framework, nothing loaded from anywhere but this server.
"use strict";

const REFRESH_MS = 3000;
const TOKEN_KEY = "codemerge.token";
/** Rows of a codebook's entries table: the newest ones (one page of `GET .../entries`). */
const ENTRY_ROWS = 1000;
/** Entries up to which the plot draws every one as a point (past it, only the top-K). */
const PLOT_POINTS = 2000;
const ENTRIES_ROUTE = "/v1/codebooks/{name}/entries";
const SVG_NS = "http://www.w3.org/2000/svg";

const state = {
  /** The previous /metrics read, {at, counters}, for rates. */
  prev: null,
  /** The route whose content `#main` shows. */
  shown: null,
  busy: false,
};

// ---------------------------------------------------------------------------------------------
// Requests

class ApiError extends Error {
  constructor(status, code, message) {
    super(`${message} (${status} ${code})`);
    this.status = status;
    this.code = code;
  }
}

function token() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

function authHeaders() {
  const t = token();
  return t ? { Authorization: `Bearer ${t}` } : {};
}

async function request(method, path, body) {
  const init = { method, headers: authHeaders(), cache: "no-store" };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const resp = await fetch(path, init);
  if (!resp.ok) throw await apiError(resp);
  return resp;
}

/** The API's one error shape, `{"error": {"code", "message"}}`, as an ApiError. */
async function apiError(resp) {
  let code = `http_${resp.status}`;
  let message = resp.statusText || "request failed";
  try {
    const e = (await resp.json()).error;
    code = e.code;
    message = e.message;
  } catch (_) {
    // No JSON body (a HEAD, a proxy's page): the status says it.
  }
  return new ApiError(resp.status, code, message);
}

const getJson = async (path) => (await request("GET", path)).json();
const codebookPath = (name) => `/v1/codebooks/${encodeURIComponent(name)}`;

// ---------------------------------------------------------------------------------------------
// /metrics

/** Prometheus text as [{name, labels, value}]; comments and malformed lines are skipped. */
function parseMetrics(text) {
  const samples = [];
  for (const line of text.split("\n")) {
    const m = /^([A-Za-z_:][A-Za-z0-9_:]*)(?:\{(.*)\})?\s+(\S+)$/.exec(line);
    if (!m) continue;
    const labels = {};
    for (const l of (m[2] || "").matchAll(/([A-Za-z_][A-Za-z0-9_]*)="((?:[^"\\]|\\.)*)"/g)) {
      labels[l[1]] = l[2].replace(/\\(.)/g, (_, c) => (c === "n" ? "\n" : c));
    }
    samples.push({ name: m[1], labels, value: Number(m[3]) });
  }
  return samples;
}

function total(samples, name, keep = () => true) {
  return samples
    .filter((s) => s.name === name && keep(s.labels))
    .reduce((sum, s) => sum + s.value, 0);
}

/** The server's counters the dashboard shows, and the leverage-state memory per codebook. */
function serverCounters(samples) {
  const memory = {};
  for (const s of samples) {
    if (s.name === "codemerge_codebook_memory_bytes") {
      memory[s.labels.codebook] = (memory[s.labels.codebook] || 0) + s.value;
    }
  }
  return {
    uploads: total(samples, "codemerge_http_requests_total", (l) =>
      l.method === "POST" && l.route === ENTRIES_ROUTE && l.status.startsWith("2")),
    merges: total(samples, "codemerge_merges_total"),
    cacheHits: total(samples, "codemerge_merge_cache_hits_total"),
    cacheMisses: total(samples, "codemerge_merge_cache_misses_total"),
    memoryTotal: Object.values(memory).reduce((a, b) => a + b, 0),
    memory,
  };
}

/** Reads /metrics; per-second rates come from this read and the one before. */
async function readMetrics() {
  const text = await (await request("GET", "/metrics")).text();
  const now = { at: performance.now(), counters: serverCounters(parseMetrics(text)) };
  const prev = state.prev;
  state.prev = now;
  const secs = prev ? (now.at - prev.at) / 1000 : 0;
  const rate = (key) => (secs > 0 ? Math.max(0, now.counters[key] - prev.counters[key]) / secs : null);
  return { ...now.counters, uploadsPerS: rate("uploads"), mergesPerS: rate("merges") };
}

// ---------------------------------------------------------------------------------------------
// Elements and formatting

function el(tag, attrs = {}, ...children) {
  return fill(document.createElement(tag), attrs, children);
}

function svg(tag, attrs = {}, ...children) {
  return fill(document.createElementNS(SVG_NS, tag), attrs, children);
}

function fill(node, attrs, children) {
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat()) {
    if (c !== null && c !== undefined) node.append(c instanceof Node ? c : String(c));
  }
  return node;
}

function bytes(n) {
  if (n === null || n === undefined) return "—";
  const units = ["B", "KiB", "MiB", "GiB", "TiB"];
  let v = n;
  let i = 0;
  while (Math.abs(v) >= 1024 && i < units.length - 1) {
    v /= 1024;
    i += 1;
  }
  return i === 0 ? `${v} B` : `${v.toFixed(1)} ${units[i]}`;
}

function bytesCell(n, cls) {
  return el("td", { class: `num ${cls}`, title: `${n} bytes` }, bytes(n));
}

function time(rfc3339) {
  if (!rfc3339) return "—";
  const secs = Math.max(0, Math.round((Date.now() - Date.parse(rfc3339)) / 1000));
  const ago = secs < 120 ? `${secs} s` : secs < 7200 ? `${Math.round(secs / 60)} min` : `${Math.round(secs / 3600)} h`;
  return `${rfc3339.replace("T", " ").replace(/\.\d+Z$/, "Z")} (${ago} ago)`;
}

const rate = (v) => (v === null ? "…" : v.toFixed(2));
const number = (v) => (Number.isInteger(v) ? String(v) : v.toPrecision(4));

function table(id, headers, rows) {
  return el("table", { id },
    el("thead", {}, el("tr", {}, headers.map((h) => el("th", {}, h)))),
    el("tbody", {}, rows));
}

function section(title, ...content) {
  return el("section", {}, el("h2", {}, title), ...content);
}

// ---------------------------------------------------------------------------------------------
// Downloads

/**
 * A link to a checkpoint. Without a token it is a plain link (the browser streams it to disk);
 * with one, the browser cannot add the header to a link, so the file is fetched with it into
 * memory and saved from a blob URL (fine for the small and medium checkpoints of a dashboard;
 * use the CLI or curl for multi-GB ones).
 */
function downloadLink(href, filename, label) {
  const onclick = (event) => {
    if (!token()) return;
    event.preventDefault();
    download(href, filename);
  };
  return el("a", { href, download: filename, class: "download", onclick }, label);
}

async function download(href, filename) {
  setStatus(`downloading ${filename}…`);
  try {
    const blob = await (await request("GET", href)).blob();
    const url = URL.createObjectURL(blob);
    const a = el("a", { href: url, download: filename });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60_000);
    setStatus("");
  } catch (e) {
    setStatus(`${filename}: ${e.message}`);
  }
}

// ---------------------------------------------------------------------------------------------
// The server

function serverPanel(m) {
  const ratio = m.cacheHits + m.cacheMisses > 0
    ? ` (${((100 * m.cacheHits) / (m.cacheHits + m.cacheMisses)).toFixed(0)} % of merges)`
    : "";
  const stat = (key, label, value) =>
    el("div", { class: "stat", "data-stat": key }, el("div", { class: "value" }, value), el("div", { class: "label" }, label));
  return section("Server", el("div", { class: "stats" },
    stat("uploads_per_s", "entry uploads / s", rate(m.uploadsPerS)),
    stat("merges_per_s", "merges / s", rate(m.mergesPerS)),
    stat("merge_cache_hits", `merge cache hits${ratio}`, String(m.cacheHits)),
    stat("memory", "memory of the leverage states", bytes(m.memoryTotal))));
}

// ---------------------------------------------------------------------------------------------
// All codebooks

async function overview() {
  const [list, m] = await Promise.all([getJson("/v1/codebooks"), readMetrics()]);
  return [serverPanel(m), codebooksSection(list.codebooks, m.memory)];
}

/** Logical − stored: what deduplication saved (0 when the chunks' own overhead is more). */
const deduplicated = (stats) => Math.max(0, stats.logical_bytes - stats.stored_bytes);

function codebooksSection(codebooks, memory) {
  const rows = codebooks.map((c) =>
    el("tr", { class: "codebook", "data-name": c.name },
      el("td", { class: "name" }, el("a", { href: `#/codebook/${encodeURIComponent(c.name)}` }, c.name)),
      el("td", { class: "num entries" }, String(c.stats.entries)),
      bytesCell(c.stats.logical_bytes, "logical"),
      bytesCell(c.stats.stored_bytes, "stored"),
      bytesCell(deduplicated(c.stats), "deduplicated"),
      bytesCell(memory[c.name] || 0, "memory"),
      el("td", { class: "last-upload" }, time(c.stats.last_upload_at))));
  const headers = ["codebook", "entries", "logical", "stored", "deduplicated (logical − stored)", "memory", "last upload"];
  return section(`Codebooks (${codebooks.length})`,
    codebooks.length ? table("codebooks", headers, rows) : el("p", { class: "muted" }, "No codebooks yet."));
}

// ---------------------------------------------------------------------------------------------
// One codebook

async function codebookView(name) {
  const path = codebookPath(name);
  const [view, leverage, m] = await Promise.all([
    getJson(path), getJson(`${path}/leverage`), readMetrics(),
  ]);
  const entries = await newestEntries(path, leverage.scores);
  return [
    serverPanel(m),
    summarySection(view, m.memory[name] || 0),
    plotSection(leverage),
    entriesSection(view, entries, leverage),
    configSection(view.config),
  ];
}

/** The newest ENTRY_ROWS entries: one page, after the seq just before them. */
async function newestEntries(path, scores) {
  const after = scores.length > ENTRY_ROWS ? scores[scores.length - ENTRY_ROWS - 1].seq : 0;
  const page = await getJson(`${path}/entries?after=${after}&limit=${ENTRY_ROWS}`);
  return page.entries;
}

function summarySection(view, memory) {
  const s = view.stats;
  const file = (what) => `${view.name}-${what}.safetensors`;
  const row = (label, ...value) => el("tr", {}, el("th", {}, label), el("td", {}, ...value));
  return section(view.name, el("table", { id: "summary", class: "kv" }, el("tbody", {},
    row("entries", String(s.entries)),
    row("logical bytes", bytes(s.logical_bytes)),
    row("stored bytes", bytes(s.stored_bytes)),
    row("deduplicated (logical − stored)", bytes(deduplicated(s))),
    row("memory of the leverage state", bytes(memory)),
    row("last upload", time(s.last_upload_at)),
    row("base", s.base_bytes === null ? "none" : [bytes(s.base_bytes), " ", downloadLink(`${codebookPath(view.name)}/base`, file("base"), "download")]),
    row("merged teacher", s.entries === 0 ? "no entries yet" : [
      `${view.config.method} of the top ${Math.min(view.config.top_k, s.entries)} `,
      downloadLink(`${codebookPath(view.name)}/merged`, file("merged"), "download"),
    ]))));
}

/**
 * seq → weight of the current top-K: the codebook's own leverage selection, the one
 * `POST .../select` with `{}` answers and the merged teacher merges.
 */
const topWeights = (leverage) => new Map(leverage.top_k.map((t) => [t.seq, t.weight]));

function plotSection(leverage) {
  const picked = leverage.top_k.map((t) =>
    el("li", {}, `seq ${t.seq}: score ${number(t.score)}, weight ${t.weight.toFixed(4)}`));
  return section(`Leverage scores (λ = ${leverage.lambda}, ${leverage.normalization})`,
    leveragePlot(leverage.scores, topWeights(leverage)),
    el("p", {}, `Top ${leverage.top_k.length}, in selection order, with their merge weights:`),
    el("ol", { id: "top-k" }, picked));
}

const PLOT = { W: 820, H: 260, left: 60, right: 20, top: 24, bottom: 36 };

/** The scores over seq as an SVG line and points; the top-K are the larger, labelled points. */
function leveragePlot(scores, weights) {
  const plot = svg("svg", { id: "leverage-plot", viewBox: `0 0 ${PLOT.W} ${PLOT.H}`, role: "img", "aria-label": "leverage score by seq" });
  if (!scores.length) {
    plot.append(svg("text", { x: PLOT.W / 2, y: PLOT.H / 2, "text-anchor": "middle", class: "axis" }, "no entries"));
    return plot;
  }
  const scale = plotScale(scores);
  plot.append(...axes(scale),
    svg("polyline", { class: "trace", points: scores.map((s) => `${scale.x(s.seq)},${scale.y(s.score)}`).join(" ") }));
  // Past PLOT_POINTS entries the line alone shows the rest: tens of thousands of circles
  // redrawn every few seconds would make the page crawl.
  const points = scores.length <= PLOT_POINTS ? scores : scores.filter((s) => weights.has(s.seq));
  for (const s of points) plot.append(...mark(s, weights.get(s.seq), scale));
  return plot;
}

/**
 * seq → x over the seqs' range; score → y over the scores' range with a margin (scores often
 * differ in the third digit: an axis from 0 would flatten them).
 */
function plotScale(scores) {
  const lo = scores[0].seq;
  const hi = scores[scores.length - 1].seq;
  const values = scores.map((s) => s.score);
  const min = Math.min(...values);
  const max = Math.max(...values);
  const margin = max > min ? (max - min) * 0.08 : Math.abs(max) * 0.1 || 1;
  const [yMin, yMax] = [min - margin, max + margin];
  const width = PLOT.W - PLOT.left - PLOT.right;
  const height = PLOT.H - PLOT.top - PLOT.bottom;
  return {
    lo, hi, min, max,
    x: (seq) => PLOT.left + (hi === lo ? width / 2 : ((seq - lo) / (hi - lo)) * width),
    y: (v) => PLOT.top + ((yMax - v) / (yMax - yMin)) * height,
  };
}

function axes(scale) {
  const { W, H, left, right, top, bottom } = PLOT;
  const label = (x, y, anchor, text) => svg("text", { class: "axis", x, y, "text-anchor": anchor }, text);
  return [
    svg("line", { class: "axis-line", x1: left, y1: H - bottom, x2: W - right, y2: H - bottom }),
    svg("line", { class: "axis-line", x1: left, y1: top, x2: left, y2: H - bottom }),
    label(left, H - 12, "start", `seq ${scale.lo}`),
    label(W - right, H - 12, "end", `seq ${scale.hi}`),
    label(left - 6, scale.y(scale.max) + 4, "end", number(scale.max)),
    label(left - 6, scale.y(scale.min) + 4, "end", number(scale.min)),
  ];
}

/** One entry's point, and for one of the top-K its seq and weight beside it. */
function mark(s, weight, scale) {
  const [cx, cy] = [scale.x(s.seq), scale.y(s.score)];
  const tip = `seq ${s.seq}: score ${number(s.score)}${weight === undefined ? "" : `, weight ${weight.toFixed(4)}`}`;
  const top = weight !== undefined;
  const point = svg("circle", { class: top ? "pt top" : "pt", "data-seq": s.seq, cx, cy, r: top ? 6 : 3 }, svg("title", {}, tip));
  if (!top) return [point];
  // Anchored inwards near the plot's edges, so the label stays inside it.
  const anchor = cx > PLOT.W - 80 ? "end" : cx < PLOT.left + 40 ? "start" : "middle";
  return [point, svg("text", { class: "top-label", x: cx, y: cy - 10, "text-anchor": anchor }, `${s.seq}: ${weight.toFixed(3)}`)];
}

function entriesSection(view, entries, leverage) {
  const scores = new Map(leverage.scores.map((s) => [s.seq, s.score]));
  const weights = topWeights(leverage);
  const rows = entries.map((e) => {
    const meta = JSON.stringify(e.metadata);
    const w = weights.get(e.seq);
    return el("tr", { class: w === undefined ? "entry" : "entry top", "data-seq": e.seq },
      el("td", { class: "num seq" }, String(e.seq)),
      el("td", { class: "created" }, time(e.created_at)),
      el("td", { class: "metadata", title: meta }, meta.length > 120 ? `${meta.slice(0, 117)}…` : meta),
      bytesCell(e.logical_bytes, "size"),
      el("td", { class: "pinned" }, e.pinned ? "pinned" : ""),
      el("td", { class: "num score" }, scores.has(e.seq) ? number(scores.get(e.seq)) : "—"),
      el("td", { class: "num weight" }, w === undefined ? "" : w.toFixed(4)),
      el("td", {}, downloadLink(`${codebookPath(view.name)}/entries/${e.seq}/checkpoint`, `${view.name}-${e.seq}.safetensors`, "checkpoint")));
  });
  const shown = entries.length < view.stats.entries ? ` (the newest ${entries.length})` : "";
  return section(`Entries (${view.stats.entries})${shown}`,
    table("entries", ["seq", "created", "metadata", "size", "pinned", "score", "top-K weight", "download"], rows));
}

function configSection(config) {
  const rows = Object.entries(config).map(([k, v]) =>
    el("tr", {}, el("th", {}, k), el("td", {}, v === null ? "null" : String(v))));
  return section("Configuration", el("table", { id: "config", class: "kv" }, el("tbody", {}, rows)));
}

// ---------------------------------------------------------------------------------------------
// The page: routes, the token prompt, the refresh loop

function route() {
  const m = /^#\/codebook\/(.+)$/.exec(location.hash);
  if (!m) return { key: "#/", name: null };
  let name = m[1];
  try {
    name = decodeURIComponent(name);
  } catch (_) {
    // A hand-typed `%` that is no escape: the name as written (the API then says 400 or 404).
  }
  return { key: location.hash, name };
}

const $ = (id) => document.getElementById(id);

function setStatus(text) {
  $("status").textContent = text;
}

/** The token prompt; `alone` (a 401) hides everything else, the page then shows nothing else. */
function showLogin(error, alone) {
  $("login").hidden = false;
  $("login-error").textContent = error;
  if (alone) {
    document.querySelector("header").hidden = true;
    $("main").replaceChildren();
    state.shown = null;
    setStatus("");
  }
  $("token-input").focus();
}

function hideLogin() {
  $("login").hidden = true;
  document.querySelector("header").hidden = false;
}

function show(r, nodes) {
  $("main").replaceChildren(...nodes);
  state.shown = r.key;
  $("crumb").replaceChildren(...(r.name ? ["/ ", r.name] : []));
  $("updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
  setStatus("");
}

async function refresh() {
  // Nothing to read while the tab is hidden, or while only the token prompt is up.
  if (state.busy || document.hidden || (!$("login").hidden && document.querySelector("header").hidden)) return;
  state.busy = true;
  const r = route();
  try {
    const nodes = await (r.name === null ? overview() : codebookView(r.name));
    if (route().key === r.key) show(r, nodes);
  } catch (e) {
    if (e.status === 401) {
      showLogin(e.message, true);
    } else {
      if (state.shown !== r.key) $("main").replaceChildren();
      setStatus(e.message);
    }
  } finally {
    state.busy = false;
  }
  if (route().key !== r.key) refresh();
}

function start() {
  $("login").addEventListener("submit", (event) => {
    event.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, $("token-input").value.trim());
    $("token-input").value = "";
    hideLogin();
    refresh();
  });
  $("token-forget").addEventListener("click", () => {
    sessionStorage.removeItem(TOKEN_KEY);
    hideLogin();
    refresh();
  });
  $("token-button").addEventListener("click", () => showLogin("", false));
  window.addEventListener("hashchange", refresh);
  document.addEventListener("visibilitychange", refresh);
  refresh();
  setInterval(refresh, REFRESH_MS);
}

start();
