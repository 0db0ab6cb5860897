#!/usr/bin/env node
// Renders an evalharness replay file in Foxglove Studio's own 3D panel and writes a PNG of it.
//
//   npm ci --prefix tests/node/foxglove3d
//   node tests/node/foxglove3d/render.mjs REPLAY.mcap OUT.png [--time SECONDS] [--layout FILE]
//       [--camera JSON] [--panel JSON] [--size WxH] [--chromium PATH] [--timeout SECONDS]
//
// What Foxglove code draws it: the whole Foxglove Studio app of @foxglove/studio-base 1.48.0
// (the npm package's prebuilt browser bundle, assets/index.js, with its lazily loaded chunks
// and workers; React 17 beside it, as Studio's web app has it), mounted by app.js with a layout
// holding only the 3D panel. Studio opens the file through its "remote-file" data source (its
// MCAP reader in its worker, over HTTP range requests to a server this script runs on
// 127.0.0.1), decodes the JSON messages, and its 3D panel (ThreeDeeRender: the SceneEntities
// extension for /replay/scene's foxglove.SceneUpdate, the transform tree from /replay/tf's
// foxglove.FrameTransforms) draws the scene with three.js in WebGL. Nothing here draws: this
// script only serves the files, points headless Chromium (playwright-core, /usr/bin/chromium,
// software WebGL through SwiftShader) at Studio and takes the screenshot of the panel.
//
// The 3D panel's configuration is the one of the layout `evalharness replay` writes beside the
// replay (REPLAY.layout.json, or --layout FILE): follow frame, camera, scene settings, topics,
// grid. --camera merges keys into its cameraState (e.g. '{"distance": 1.8, "phi": 60}'), --panel
// into the panel's configuration (e.g. '{"scene": {"transforms": {"lineWidth": 0}}}'). With
// --time, Studio seeks to that many seconds after the file's first message (default 0: the
// first step); the screenshot is taken once the drawn panel stops changing.
//
// --size is the browser window's (default 1280x800); the PNG is the panel's part of it.
//
// Prints one JSON line on stdout: {"png", "width", "height" (the PNG's), "seconds" (the whole
// run), "time" (Studio's playback time shown, in seconds), "missing" (paths Studio asked this
// server for in vain), "errors" (Studio's page errors, console errors, such as its player's
// problems with a topic, and failed requests)}; exit status 0, or 1 with the reason and those
// errors on stderr; 2 for a usage error.

import { createReadStream } from "node:fs";
import { open, readFile, stat, writeFile } from "node:fs/promises";
import { createServer } from "node:http";
import { createRequire } from "node:module";
import path from "node:path";
import process from "node:process";
import { fileURLToPath } from "node:url";

import { McapIndexedReader } from "@mcap/core";
import { chromium } from "playwright-core";

const HERE = path.dirname(fileURLToPath(import.meta.url));
const require = createRequire(import.meta.url);
const STUDIO = path.dirname(require.resolve("@foxglove/studio-base/package.json"));
const REACT = path.dirname(require.resolve("react/package.json"));
const REACT_DOM = path.dirname(require.resolve("react-dom/package.json"));
const LAYOUT_ID = "evalharness-replay";
const errors = [];

function usage(message) {
  process.stderr.write(`render.mjs: ${message}\n`);
  process.exit(2);
}

function parseArgs(argv) {
  const opts = { time: 0, size: [1280, 800], timeout: 120, chromium: "/usr/bin/chromium" };
  const positional = [];
  for (let i = 0; i < argv.length; i++) {
    const a = argv[i];
    const value = () => {
      if (i + 1 >= argv.length) {
        usage(`${a} needs a value`);
      }
      return argv[++i];
    };
    if (a === "--time") {
      opts.time = Number(value());
    } else if (a === "--layout") {
      opts.layout = value();
    } else if (a === "--camera") {
      opts.camera = JSON.parse(value());
    } else if (a === "--panel") {
      opts.panel = JSON.parse(value());
    } else if (a === "--size") {
      opts.size = value().split("x").map(Number);
    } else if (a === "--chromium") {
      opts.chromium = value();
    } else if (a === "--timeout") {
      opts.timeout = Number(value());
    } else if (a.startsWith("--")) {
      usage(`unknown option ${a}`);
    } else {
      positional.push(a);
    }
  }
  if (positional.length !== 2) {
    usage("usage: render.mjs REPLAY.mcap OUT.png [options]");
  }
  [opts.replay, opts.out] = positional;
  if (!(opts.time >= 0) || opts.size.length !== 2 || !opts.size.every((n) => n >= 64)) {
    usage("bad --time or --size");
  }
  return opts;
}

// objects merged key by key, anything else replaced
function merge(into, from) {
  for (const [k, v] of Object.entries(from)) {
    const isObject = (x) => x !== null && typeof x === "object" && !Array.isArray(x);
    into[k] = isObject(v) && isObject(into[k]) ? merge(into[k], v) : v;
  }
  return into;
}

// The layout Studio gets: the 3D panel of the replay's own layout, alone.
async function panelLayout(opts) {
  const file = opts.layout ?? opts.replay.replace(/\.mcap$/, "") + ".layout.json";
  const full = JSON.parse(await readFile(file, "utf8"));
  const [id, config] = Object.entries(full.configById).find(([k]) => k.startsWith("3D!")) ?? [];
  if (!id) {
    throw new Error(`${file} has no 3D panel`);
  }
  const panel = merge(structuredClone(config), opts.panel ?? {});
  panel.cameraState = { ...panel.cameraState, ...opts.camera };
  return {
    configById: { [id]: panel },
    globalVariables: {},
    userNodes: {},
    playbackConfig: { speed: 1 },
    layout: id,
  };
}

const TYPES = {
  ".html": "text/html; charset=utf-8",
  ".js": "text/javascript; charset=utf-8",
  ".wasm": "application/wasm",
  ".png": "image/png",
  ".ttf": "font/ttf",
  ".json": "application/json",
};

function page(config) {
  return `<!doctype html>
<html><head><meta charset="utf-8"><title>evalharness replay in Foxglove Studio</title>
<style>html, body, #root { margin: 0; width: 100%; height: 100%; }</style></head>
<body><div id="root"></div>
<script>window.EVALHARNESS = ${JSON.stringify(config)};</script>
<script src="/react/umd/react.production.min.js"></script>
<script src="/react-dom/umd/react-dom.production.min.js"></script>
<script>window.react = window.React; window["react-dom"] = window.ReactDOM;</script>
<script src="/studio/assets/index.js"></script>
<script src="/app.js"></script>
</body></html>`;
}

// A static server with the byte ranges Studio's remote-file reader asks for.
function serve(routes) {
  const server = createServer(async (req, res) => {
    try {
      const url = new URL(req.url, "http://127.0.0.1");
      let file;
      if (url.pathname === "/") {
        res.writeHead(200, { "content-type": TYPES[".html"] });
        res.end(routes.html);
        return;
      }
      if (url.pathname === "/favicon.ico") {
        res.writeHead(204);
        res.end();
        return;
      }
      for (const [prefix, dir] of Object.entries(routes.dirs)) {
        if (url.pathname.startsWith(prefix)) {
          const rel = decodeURIComponent(url.pathname.slice(prefix.length));
          const resolved = path.resolve(dir, rel);
          if (resolved.startsWith(path.resolve(dir) + path.sep)) {
            file = resolved;
          }
        }
      }
      if (routes.files[url.pathname]) {
        file = routes.files[url.pathname];
      }
      const info = file && (await stat(file).catch(() => undefined));
      if (!info?.isFile()) {
        routes.missing.push(url.pathname);
        res.writeHead(404);
        res.end();
        return;
      }
      const headers = {
        "content-type": TYPES[path.extname(file)] ?? "application/octet-stream",
        "accept-ranges": "bytes",
        "cache-control": "no-store",
      };
      const range = /^bytes=(\d*)-(\d*)$/.exec(req.headers.range ?? "");
      let start = 0;
      let end = info.size - 1;
      let status = 200;
      if (range) {
        if (range[1] === "") {
          start = Math.max(0, info.size - Number(range[2]));
        } else {
          start = Number(range[1]);
          end = range[2] === "" ? end : Math.min(end, Number(range[2]));
        }
        if (start > end) {
          res.writeHead(416, { "content-range": `bytes */${info.size}` });
          res.end();
          return;
        }
        status = 206;
        headers["content-range"] = `bytes ${start}-${end}/${info.size}`;
      }
      headers["content-length"] = String(end - start + 1);
      res.writeHead(status, headers);
      if (req.method === "HEAD" || info.size === 0) {
        res.end();
        return;
      }
      createReadStream(file, { start, end }).pipe(res);
    } catch (err) {
      res.writeHead(500);
      res.end(String(err));
    }
  });
  return new Promise((resolve) => server.listen(0, "127.0.0.1", () => resolve(server)));
}

async function firstMessageTime(file) {
  const handle = await open(file, "r");
  try {
    const readable = {
      size: async () => BigInt((await handle.stat()).size),
      read: async (offset, length) => {
        const buffer = new Uint8Array(Number(length));
        await handle.read(buffer, 0, buffer.length, Number(offset));
        return buffer;
      },
    };
    const reader = await McapIndexedReader.Initialize({ readable });
    if (!reader.statistics || reader.statistics.messageCount === 0n) {
      throw new Error(`${file} has no messages (or no statistics)`);
    }
    return reader.statistics.messageStartTime;
  } finally {
    await handle.close();
  }
}

// --time is from the file's first message; Studio's time= deep link wants an RFC 3339 time
async function seekTime(file, seconds) {
  const start = await firstMessageTime(file);
  const ns = start + BigInt(Math.round(seconds * 1e9));
  const sec = ns / 1_000_000_000n;
  const nsec = String(ns % 1_000_000_000n).padStart(9, "0");
  return new Date(Number(sec) * 1000).toISOString().replace(/\.\d+Z$/, `.${nsec}Z`);
}

async function main() {
  const opts = parseArgs(process.argv.slice(2));
  const started = Date.now();
  const layout = await panelLayout(opts);
  const routes = {
    html: page({ layoutId: LAYOUT_ID, layout }),
    dirs: { "/studio/": STUDIO, "/react/": REACT, "/react-dom/": REACT_DOM },
    files: { "/app.js": path.join(HERE, "app.js"), "/data/replay.mcap": path.resolve(opts.replay) },
    missing: [],
  };
  const server = await serve(routes);
  const origin = `http://127.0.0.1:${server.address().port}`;
  const browser = await chromium.launch({
    executablePath: opts.chromium,
    args: ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"],
  });
  try {
    const context = await browser.newContext({
      viewport: { width: opts.size[0], height: opts.size[1] },
      deviceScaleFactor: 1,
    });
    // Studio's own stores, as a returning user has them: the panel-settings hint already seen,
    // the left sidebar closed (so the panel has the window's width)
    await context.addInitScript(() => {
      localStorage.setItem(
        "studio.profile-data",
        JSON.stringify({ onboarding: { settingsTooltipShownForPanelTypes: ["3D"] } }),
      );
      localStorage.setItem(
        "fox.workspace",
        JSON.stringify({ state: { leftSidebarOpen: false, sidebarItem: null }, version: 0 }),
      );
    });
    const tab = await context.newPage();
    tab.on("pageerror", (err) => errors.push(`page error: ${err.message}`));
    tab.on("console", (msg) => {
      if (msg.type() === "error") {
        errors.push(`console: ${msg.text()}`);
      }
    });
    tab.on("response", (res) => {
      if (res.status() >= 400) {
        errors.push(`HTTP ${res.status()}: ${res.url()}`);
      }
    });
    const query = new URLSearchParams({
      ds: "remote-file",
      "ds.url": `${origin}/data/replay.mcap`,
      layoutId: LAYOUT_ID,
    });
    query.set("time", await seekTime(opts.replay, opts.time));
    await tab.goto(`${origin}/?${query}`);
    const deadline = started + opts.timeout * 1000;
    const left = () => Math.max(1, deadline - Date.now());
    const panel = tab.locator('[data-testid^="panel-mouseenter-container 3D!"]').first();
    await panel.locator("canvas").waitFor({ state: "visible", timeout: left() });
    // the playback bar appears once the player has the file
    await tab.getByTitle("Seek forward").waitFor({ state: "visible", timeout: left() });
    // done when two screenshots a second apart are the same (the scene's geometry comes in the
    // first message, the poses keep arriving until the seek settles)
    let previous;
    let shot;
    for (;;) {
      await tab.waitForTimeout(1000);
      shot = await panel.screenshot({ animations: "disabled", timeout: left() });
      if (previous?.equals(shot)) {
        break;
      }
      if (Date.now() > deadline) {
        throw new Error(`the panel did not settle in ${opts.timeout} s`);
      }
      previous = shot;
    }
    await writeFile(opts.out, shot);
    const box = await panel.boundingBox();
    process.stdout.write(
      JSON.stringify({
        png: opts.out,
        width: Math.round(box.width),
        height: Math.round(box.height),
        seconds: (Date.now() - started) / 1000,
        time: await tab
          .locator('[data-testid="PlaybackTime-text"] input')
          .inputValue()
          .catch(() => null),
        missing: routes.missing,
        errors,
      }) + "\n",
    );
  } finally {
    await browser.close();
    server.close();
  }
}

main().catch((err) => {
  process.stderr.write(`render.mjs: ${err.stack ?? err}\n${errors.join("\n")}\n`);
  process.exit(1);
});
