// The dashboard (/ui) in a real headless Chromium, driven by playwright-core.
//
//   node tests/ui/ui_test.mjs BINARY SCREENSHOT_DIR   (scripts/ui_test.sh sets it up)
//
// Starts the binary twice on free loopback ports with temp data dirs: once without tokens and
// once with a tokens file (an admin token the test writes with, a reader token the page gets).
// Fills codebooks through the API (small F32 safetensors written here), then checks what the
// page renders against what was stored: the codebook list and its counts, a codebook's entries
// table and leverage plot (one point per entry, the API's top-K marked with their weights), the
// page following a run that pushes and pins while it is open, checkpoint downloads byte for
// byte, and a protected server that shows nothing but the token prompt until a reader token is
// entered. Every request the page makes must stay on the server's origin, and the page must log
// no script error. Exits non-zero on the first failed check.

import { spawn } from "node:child_process";
import { mkdtempSync, readFileSync, rmSync, writeFileSync } from "node:fs";
import { createRequire } from "node:module";
import os from "node:os";
import path from "node:path";

const [binary, shots] = process.argv.slice(2);
if (!binary || !shots || !process.env.CODEMERGE_UI_NODE || !process.env.CODEMERGE_UI_CHROMIUM) {
  console.error("usage: CODEMERGE_UI_NODE=DIR CODEMERGE_UI_CHROMIUM=PATH node tests/ui/ui_test.mjs BINARY SCREENSHOT_DIR");
  process.exit(2);
}
const require = createRequire(path.join(path.resolve(process.env.CODEMERGE_UI_NODE), "ui_test.js"));
const { chromium } = require("playwright-core");

const DIM = 4;
/** Page checks wait this long for the page to show something (it refreshes every 3 s). */
const WAIT_MS = 20_000;
const ADMIN = `ui-admin-${process.pid}`;
const READER = `ui-reader-${process.pid}`;

// ---------------------------------------------------------------------------------------------
// Checks

let checks = 0;

function check(name, ok, detail = "") {
  checks += 1;
  if (!ok) throw new Error(`FAIL ${name}${detail ? `: ${detail}` : ""}`);
  console.log(`  ok   ${name}`);
}

function equal(name, got, want) {
  check(name, JSON.stringify(got) === JSON.stringify(want), `got ${JSON.stringify(got)}, want ${JSON.stringify(want)}`);
}

/** Waits until `probe()` equals `want`, then checks it (the last value is what a failure shows). */
async function eventually(name, probe, want) {
  const until = Date.now() + WAIT_MS;
  let got;
  for (;;) {
    got = await probe();
    if (JSON.stringify(got) === JSON.stringify(want) || Date.now() > until) break;
    await new Promise((r) => setTimeout(r, 200));
  }
  equal(name, got, want);
}

// ---------------------------------------------------------------------------------------------
// The server and its API

/** The servers running, stopped on the way out whatever ends the test. */
const running = new Set();
for (const signal of ["SIGINT", "SIGTERM"]) {
  process.on(signal, () => {
    for (const server of running) server.stop();
    process.exit(1);
  });
}

class Server {
  constructor(tokens) {
    this.dir = mkdtempSync(path.join(os.tmpdir(), "codemerge-ui-"));
    this.tokens = tokens;
    const args = ["serve", "--listen", "127.0.0.1:0", "--data-dir", path.join(this.dir, "data")];
    if (tokens) {
      writeFileSync(path.join(this.dir, "tokens.json"), JSON.stringify(tokens));
      args.push("--tokens", path.join(this.dir, "tokens.json"));
    }
    this.log = [];
    this.proc = spawn(binary, args, { stdio: ["ignore", "ignore", "pipe"], env: { ...process.env, CODEMERGE_LOG: "info" } });
    running.add(this);
  }

  /** Resolves when the server logs `listen=ADDR`. */
  ready() {
    return new Promise((resolve, reject) => {
      const timer = setTimeout(() => reject(new Error(`no listen=ADDR in 30 s:\n${this.log.join("\n")}`)), 30_000);
      let buffered = "";
      this.proc.stderr.on("data", (chunk) => {
        buffered += chunk.toString("utf8");
        const lines = buffered.split("\n");
        buffered = lines.pop();
        for (const raw of lines) {
          const line = raw.replace(/\x1b\[[0-9;]*m/g, "");
          this.log.push(line);
          const m = /listen=(\S+)/.exec(line);
          if (m && !this.base) {
            this.base = `http://${m[1]}`;
            clearTimeout(timer);
            resolve(this);
          }
        }
      });
      this.proc.on("exit", (code) => reject(new Error(`codemerge exited (${code}):\n${this.log.join("\n")}`)));
    });
  }

  async api(method, route, body, headers = {}) {
    const auth = this.tokens ? { Authorization: `Bearer ${ADMIN}` } : {};
    const resp = await fetch(this.base + route, { method, body, headers: { ...auth, ...headers } });
    if (!resp.ok) throw new Error(`${method} ${route}: ${resp.status} ${await resp.text()}`);
    return resp;
  }

  async json(method, route, value) {
    const body = value === undefined ? undefined : JSON.stringify(value);
    return (await this.api(method, route, body, { "Content-Type": "application/json" })).json();
  }

  async createCodebook(name, config) {
    await this.json("PUT", `/v1/codebooks/${name}`, config);
  }

  /** Uploads entry (fingerprint, checkpoint, metadata); answers the EntryCreated JSON. */
  async push(name, fingerprint, checkpoint, metadata) {
    const form = new FormData();
    form.append("fingerprint", JSON.stringify(fingerprint));
    form.append("checkpoint", new Blob([checkpoint]), "ckpt.safetensors");
    form.append("metadata", JSON.stringify(metadata));
    return (await this.api("POST", `/v1/codebooks/${name}/entries`, form)).json();
  }

  stop() {
    running.delete(this);
    this.proc.kill("SIGTERM");
    rmSync(this.dir, { recursive: true, force: true });
  }
}

/** A safetensors file of one F32 tensor `w`: 8-byte LE header length, JSON header, data. */
function safetensors(values) {
  const data = Buffer.from(new Float32Array(values).buffer);
  let header = JSON.stringify({ w: { dtype: "F32", shape: [values.length], data_offsets: [0, data.length] } });
  header += " ".repeat((8 - (header.length % 8)) % 8);
  const prefix = Buffer.alloc(8);
  prefix.writeBigUInt64LE(BigInt(header.length));
  return Buffer.concat([prefix, Buffer.from(header, "utf8"), data]);
}

/** Deterministic pseudo-random numbers in [-1, 1) (a small LCG), so scores differ per entry. */
function numbers(seed, n) {
  let s = seed >>> 0;
  return Array.from({ length: n }, () => {
    s = (Math.imul(s, 1664525) + 1013904223) >>> 0;
    return s / 2 ** 31 - 1;
  });
}

/**
 * Pushes `count` entries to codebook `name`; answers the checkpoints by seq. With `same`, every
 * entry has the same 64 KiB checkpoint, which deduplication then stores once.
 */
async function fill(server, name, count, seed, same = false) {
  const checkpoints = new Map();
  for (let i = 0; i < count; i += 1) {
    const checkpoint = same ? safetensors(numbers(seed, 16384)) : safetensors(numbers(seed + 7 * i, 8));
    const created = await server.push(name, numbers(seed + 13 * i, DIM), checkpoint, { step: 100 * (i + 1), run: name });
    checkpoints.set(created.seq, checkpoint);
  }
  return checkpoints;
}

// ---------------------------------------------------------------------------------------------
// The page

/** A page that records every request it makes and every script error it logs. */
async function openPage(browser) {
  const context = await browser.newContext({ acceptDownloads: true, viewport: { width: 1280, height: 900 } });
  const page = await context.newPage();
  page.requests = [];
  page.errors = [];
  page.on("request", (r) => page.requests.push(r.url()));
  page.on("pageerror", (e) => page.errors.push(String(e)));
  page.on("console", (m) => {
    // Chromium logs every non-2xx fetch as "Failed to load resource"; the 401s are expected.
    if (m.type() === "error" && !m.text().startsWith("Failed to load resource")) page.errors.push(m.text());
  });
  return page;
}

function pageStayedHome(page, server) {
  const away = page.requests.filter((u) => !u.startsWith(`${server.base}/`) && !u.startsWith("blob:"));
  equal("every request of the page went to the server itself", away, []);
  equal("the page logged no script error", page.errors, []);
}

const rowsText = (page, selector, cells) =>
  page.$$eval(selector, (rows, cells) => rows.map((r) => cells.map((c) => r.querySelector(c)?.textContent.trim() ?? null)), cells);

const count = (page, selector) => page.locator(selector).count();

/** Clicks a download link and answers the downloaded bytes. */
async function download(page, selector) {
  const [dl] = await Promise.all([page.waitForEvent("download"), page.locator(selector).first().click()]);
  return readFileSync(await dl.path());
}

async function shoot(page, name) {
  await page.screenshot({ path: path.join(shots, `${name}.png`), fullPage: true });
}

// ---------------------------------------------------------------------------------------------
// The server without tokens

async function openServer(browser) {
  console.log("== a server without tokens");
  const server = await new Server(null).ready();
  try {
    await server.createCodebook("alpha", { fingerprint_dim: DIM, top_k: 2 });
    await server.createCodebook("beta", { fingerprint_dim: DIM });
    await server.createCodebook("empty", { fingerprint_dim: DIM });
    const alpha = await fill(server, "alpha", 5, 1);
    await fill(server, "beta", 2, 100, true);
    const base = safetensors(numbers(999, 8));
    await server.api("PUT", "/v1/codebooks/alpha/base", base);

    const page = await openPage(browser);
    await page.goto(`${server.base}/ui`);
    await overviewChecks(page, server, base);
    await shoot(page, "overview");
    await page.click('tr.codebook[data-name="alpha"] a');
    await codebookChecks(page, server, alpha, base);
    await followsARun(page, server, alpha);
    await shoot(page, "codebook");
    equal("a checkpoint downloads from its link", (await download(page, 'tr.entry[data-seq="2"] a.download')).equals(alpha.get(2)), true);
    await unknownCodebooks(page);
    pageStayedHome(page, server);
    await page.context().close();
  } finally {
    server.stop();
  }
}

async function overviewChecks(page, server, base) {
  const { codebooks } = await server.json("GET", "/v1/codebooks");
  const newest = async (name) => (await server.json("GET", `/v1/codebooks/${name}/entries`)).entries
    .map((e) => e.created_at).sort().pop() ?? null;
  equal("stats.last_upload_at is the newest entry's created_at, null when empty",
    codebooks.map((c) => c.stats.last_upload_at), [await newest("alpha"), await newest("beta"), null]);
  equal("stats.base_bytes is the base's size, null without one",
    codebooks.map((c) => c.stats.base_bytes), [base.length, null, null]);
  await eventually("the list shows every codebook with its entry count",
    () => rowsText(page, "tr.codebook", [".name", ".entries"]),
    [["alpha", "5"], ["beta", "2"], ["empty", "0"]]);
  const lastUpload = await rowsText(page, "tr.codebook", [".last-upload"]);
  check("a filled codebook shows its last upload time",
    lastUpload[0][0].startsWith(codebooks[0].stats.last_upload_at.replace("T", " ").replace(/\.\d+Z$/, "Z")), lastUpload[0][0]);
  equal("an empty codebook has no last upload", lastUpload[2][0], "—");
  const titles = await page.$$eval("tr.codebook", (rows) => rows.map((r) =>
    ["logical", "stored", "deduplicated"].map((c) => r.querySelector(`.${c}`).getAttribute("title"))));
  equal("logical, stored and deduplicated (logical − stored) bytes are the API's",
    titles, codebooks.map((c) => [c.stats.logical_bytes, c.stats.stored_bytes, Math.max(0, c.stats.logical_bytes - c.stats.stored_bytes)].map((n) => `${n} bytes`)));
  const beta = codebooks[1].stats;
  check("twice the same checkpoint shows as deduplicated bytes", beta.logical_bytes - beta.stored_bytes > 60_000,
    JSON.stringify(beta));
  await eventually("the server panel shows a rate once it has read /metrics twice",
    async () => /^\d+\.\d\d$/.test(await page.locator('[data-stat="uploads_per_s"] .value').textContent()), true);
  check("the server panel shows the leverage states' memory",
    !/^0 B$/.test(await page.locator('[data-stat="memory"] .value').textContent()));
}

/** The API's leverage report of `name`, to compare the plot and the table with. */
async function expectedTop(server, name) {
  const lev = await server.json("GET", `/v1/codebooks/${name}/leverage`);
  return lev.top_k.map((t) => [String(t.seq), t.weight.toFixed(4)]).sort();
}

async function codebookChecks(page, server, alpha, base) {
  await eventually("the codebook page plots one point per entry", () => count(page, "#leverage-plot circle.pt"), 5);
  equal("the top-K (k = 2) are marked", await count(page, "#leverage-plot circle.pt.top"), 2);
  const want = await expectedTop(server, "alpha");
  const marked = await page.$$eval("#leverage-plot circle.pt.top", (cs) => cs.map((c) => c.getAttribute("data-seq")));
  equal("the marked points are the API's top-K", marked.sort(), want.map(([seq]) => seq));
  equal("the table gives the top-K their merge weights",
    (await rowsText(page, "tr.entry.top", [".seq", ".weight"])).sort(), want);
  equal("the entries table lists every entry with its metadata and size",
    await rowsText(page, "tr.entry", [".seq", ".metadata", ".pinned"]),
    [...alpha.keys()].map((seq) => [String(seq), JSON.stringify({ run: "alpha", step: 100 * seq }), ""]));
  const sizes = await page.$$eval("tr.entry .size", (cs) => cs.map((c) => c.getAttribute("title")));
  equal("sizes are the checkpoints' bytes", sizes, [...alpha.values()].map((c) => `${c.length} bytes`));
  const config = await rowsText(page, "#config tr", ["th", "td"]);
  check("the configuration is shown", config.some(([k, v]) => k === "top_k" && v === "2"), JSON.stringify(config));
  const summary = await page.locator("#summary").textContent();
  check("the base is shown with its size", summary.includes(`base${base.length} B download`), summary);
  equal("the base downloads from its link", (await download(page, '#summary a[href$="/base"]')).equals(base), true);
  const lev = await server.json("GET", "/v1/codebooks/alpha/leverage");
  equal("the merged teacher downloads from its link, a merge of the top-K",
    mergedSelection(await download(page, '#summary a[href$="/merged"]')), JSON.stringify(lev.top_k.map((t) => t.seq)));
}

/** The `codemerge.selected` of a merged checkpoint's header. */
function mergedSelection(file) {
  const len = Number(file.readBigUInt64LE(0));
  return JSON.parse(file.subarray(8, 8 + len).toString("utf8")).__metadata__["codemerge.selected"];
}

/** While the page is open, a run pushes an entry and pins one: the page follows by itself. */
async function followsARun(page, server, alpha) {
  const checkpoint = safetensors(numbers(4242, 8));
  const created = await server.push("alpha", numbers(4343, DIM), checkpoint, { step: 600, run: "alpha" });
  alpha.set(created.seq, checkpoint);
  await server.json("PATCH", "/v1/codebooks/alpha/entries/3", { pinned: true });
  await eventually("a pushed entry appears without a reload", () => count(page, "#leverage-plot circle.pt"), 6);
  await eventually("a pin appears without a reload",
    () => rowsText(page, 'tr.entry[data-seq="3"]', [".pinned"]), [["pinned"]]);
  const want = await expectedTop(server, "alpha");
  await eventually("the marks follow the new top-K",
    async () => (await rowsText(page, "tr.entry.top", [".seq", ".weight"])).sort(), want);
}

/** A codebook that is not there, or a name that is no name: the API's error, nothing else. */
async function unknownCodebooks(page) {
  for (const [hash, code] of [["#/codebook/nope", "codebook_not_found"], ["#/codebook/%zz", "invalid_name"]]) {
    await page.evaluate((h) => { location.hash = h; }, hash);
    await eventually(`${hash} says ${code}`, async () => (await page.locator("#status").textContent()).includes(code), true);
    equal(`${hash} shows no other codebook's page`, await count(page, "#main section"), 0);
  }
  await page.evaluate(() => { location.hash = "#/"; });
  await eventually("back on the list", () => count(page, "tr.codebook"), 3);
}

// ---------------------------------------------------------------------------------------------
// The server with tokens

async function protectedServer(browser) {
  console.log("== a server with tokens");
  const server = await new Server([{ token: ADMIN, role: "admin" }, { token: READER, role: "reader" }]).ready();
  try {
    await server.createCodebook("secret", { fingerprint_dim: DIM });
    const secret = await fill(server, "secret", 3, 50);
    const page = await openPage(browser);
    await page.goto(`${server.base}/ui`);
    await eventually("without a token the page asks for one", () => page.locator("#login").isVisible(), true);
    await promptAlone(page, "without a token");
    await shoot(page, "token-prompt");

    await page.fill("#token-input", "not-a-token");
    await page.click('#login button[type="submit"]');
    await eventually("a wrong token is refused with the server's message",
      async () => /valid token/.test(await page.locator("#login-error").textContent()), true);
    await promptAlone(page, "with a wrong token");

    await page.fill("#token-input", READER);
    await page.click('#login button[type="submit"]');
    await eventually("a reader token shows the codebooks", () => rowsText(page, "tr.codebook", [".name", ".entries"]), [["secret", "3"]]);
    check("the prompt is gone", !(await page.locator("#login").isVisible()));
    await page.click('tr.codebook[data-name="secret"] a');
    await eventually("a reader sees a codebook's plot", () => count(page, "#leverage-plot circle.pt"), 3);
    await shoot(page, "protected-codebook");
    equal("a download carries the token", (await download(page, 'tr.entry[data-seq="1"] a.download')).equals(secret.get(1)), true);
    pageStayedHome(page, server);
    await page.context().close();
  } finally {
    server.stop();
  }
}

/** Only the prompt and its error: no codebook, no server panel, no header. */
async function promptAlone(page, when) {
  equal(`${when}, no codebook is shown`, await count(page, "tr.codebook, section"), 0);
  check(`${when}, the page names no codebook`, !(await page.locator("body").innerText()).includes("secret"));
  check(`${when}, the header is hidden`, !(await page.locator("header").isVisible()));
}

// ---------------------------------------------------------------------------------------------

const browser = await chromium.launch({
  executablePath: process.env.CODEMERGE_UI_CHROMIUM,
  // Root in a container has no user namespaces for Chromium's sandbox.
  args: ["--no-sandbox", "--disable-dev-shm-usage"],
});
try {
  await openServer(browser);
  await protectedServer(browser);
  console.log(`ui test: ${checks} checks passed; screenshots in ${shots}`);
} catch (e) {
  console.error(e.stack || String(e));
  process.exitCode = 1;
} finally {
  await browser.close();
}
