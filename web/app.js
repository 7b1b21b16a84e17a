// flexstate dashboard: one script for every page (the page's kind is <body data-page>).
// Everything it shows comes from the documented REST API (/openapi.json) with the
// browser's cookie; plots are uPlot (vendored, web/vendor/uplot). No build step.
"use strict";

const page = document.body.dataset.page;
const pageId = document.body.dataset.id || "";
const $ = (sel, el = document) => el.querySelector(sel);
// For the browser tests and the curious: every plot drawn, and the series it was given.
window.flexstate = { plots: [], series: [], ready: false, latestSeq: null, requests: 0 };

const SETTLE_THRESHOLD = 0.5; // m/s², §6.6.1: RMS tip acceleration below which a move is settled
const FLAGS = [
  [1, "warming up", "rgba(120,120,120,0.35)"],
  [2, "low excitation", "rgba(230,160,0,0.45)"],
  [4, "grid edge", "rgba(200,0,200,0.45)"],
  [8, "excluded sensor", "rgba(220,0,0,0.55)"],
  [16, "time gap", "rgba(0,0,0,0.6)"],
  [32, "unusable reading", "rgba(255,60,60,0.7)"],
];
const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf"];

function setStatus(text) {
  const s = $("#status");
  if (s) s.textContent = text;
}

// A series answer, remembered with the URL it came from (the browser tests ask the API the same).
async function series(path) {
  const json = await api(path);
  json.url = path;
  window.flexstate.series.push(json);
  return json;
}

async function api(path) {
  window.flexstate.requests++;
  const r = await fetch(path, { headers: { Accept: "application/json" }, credentials: "same-origin" });
  if (r.status === 401) {
    location.href = "/login";
    throw new Error("not logged in");
  }
  if (!r.ok) {
    let detail = r.statusText;
    try {
      const p = await r.json();
      detail = p.detail || p.title || detail;
    } catch (_) { /* not a problem document */ }
    throw new Error(`${path}: ${r.status} ${detail}`);
  }
  return r.json();
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "text") e.textContent = v;
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c);
  return e;
}

const num = (v, digits = 3) => (v === null || v === undefined || !Number.isFinite(v) ? "—" : v.toFixed(digits));
const when = (ms) => (ms ? new Date(ms).toLocaleString() : "—");

function row(cells) {
  const tr = el("tr");
  for (const c of cells) tr.append(c instanceof Node ? el("td", {}, c) : el("td", { text: c }));
  return tr;
}

// Keeps plot `u` as wide as its figure (the page's scrollbar appearing narrows it, and so
// does a narrower window).
function fitWidth(u, fig) {
  new ResizeObserver(() => {
    const w = Math.max(280, fig.clientWidth - 12);
    if (Math.abs(w - u.width) > 1) u.setSize({ width: w, height: u.height });
  }).observe(fig);
}

function link(href, text) {
  return el("a", { href, text });
}

// ---------- linked time-series plots ----------

// What each plot of a run page draws: [key, layout] with layout "envelope" (min and max of
// each bucket traced in turn, so a spike shows), "upper"/"lower" (a band's edges).
function runPlots(layout) {
  const plots = [
    { id: "drive", title: "Drive: position, setpoint and command", unit: "m",
      series: [["drive_position_m"], ["setpoint_m"], ["command_m"]] },
  ];
  for (const s of layout) {
    plots.push({ id: `acc-${s}`, title: `Accelerometer ${s}: measured and estimated output`, unit: "m/s²",
      series: [[`acc:${s}`], [`acc_est:${s}`]] });
  }
  plots.push({ id: "tip", title: "Tip estimate: position and velocity", unit: "m", unit2: "m/s",
    series: [["tip_position_m"], ["tip_velocity_m_s", "envelope", 2]] });
  plots.push({ id: "payload", title: "Identified payload, spread band, selected candidate", unit: "kg", unit2: "candidate",
    series: [["payload_kg"], ["payload_high_kg", "upper"], ["payload_low_kg", "lower"], ["selected", "envelope", 2]],
    band: ["payload_high_kg", "payload_low_kg"] });
  return plots;
}

// The x values and each signal's values of a series answer, laid out for uPlot.
function columns(json, keys) {
  const n = json.t_s.length;
  const bySig = Object.fromEntries(json.signals.map((s) => [s.key, s]));
  const half = json.decimated && n > 1 ? (json.t_s[n - 1] - json.t_s[0]) / (n - 1) / 2 : 0;
  const x = [];
  for (let i = 0; i < n; i++) {
    x.push(json.t_s[i]);
    if (json.decimated) x.push(json.t_s[i] + half);
  }
  const ys = keys.map(([key, how = "envelope"]) => {
    const s = bySig[key];
    const out = [];
    const mid = (i) => (s.min[i] === null || s.max[i] === null ? null : (s.min[i] + s.max[i]) / 2);
    for (let i = 0; i < n; i++) {
      const lo = s ? s.min[i] : null, hi = s ? s.max[i] : null;
      if (!json.decimated) out.push(how === "lower" ? lo : hi);
      else if (how === "upper") out.push(hi, hi);
      else if (how === "lower") out.push(lo, lo);
      // Falling into the next bucket: its maximum came first (a ramp stays a ramp).
      else if (s && i + 1 < n && mid(i) !== null && mid(i + 1) !== null && mid(i + 1) < mid(i)) out.push(hi, lo);
      else out.push(lo, hi);
    }
    return out;
  });
  return { x, ys, flags: json.flags, t: json.t_s };
}

class PlotGroup {
  // specs: runPlots(); container: element; onZoom(min, max) asks for data of a range.
  constructor(container, specs, json, onZoom) {
    this.specs = specs;
    this.onZoom = onZoom;
    this.events = [];
    this.plots = [];
    this.syncing = false;
    const sigs = Object.fromEntries(json.signals.map((s) => [s.key, s]));
    for (const spec of specs) {
      const fig = el("figure", { class: "plot", id: `plot-${spec.id}` });
      fig.append(el("figcaption", { text: spec.title }));
      container.append(fig);
      const width = Math.max(280, Math.min(fig.clientWidth - 12, 1700));
      const series = [{ label: "run time, s", value: (u, v) => (v == null ? "—" : v.toFixed(3)) }];
      spec.series.forEach(([key, how, scale], i) => {
        const sig = sigs[key] || { label: key, unit: "" };
        const band = how === "upper" || how === "lower";
        // A measured reading drawn wide and pale, so its estimate shows on top of it.
        const measured = key.startsWith("acc:");
        series.push({
          label: `${sig.label} (${sig.unit})`,
          stroke: band ? "rgba(44,160,44,0.5)" : measured ? "rgba(31,119,180,0.45)" : COLORS[i % COLORS.length],
          width: band ? 0.5 : measured ? 3 : 1.25,
          scale: scale === 2 ? "y2" : "y",
          spanGaps: false,
          points: { show: false },
        });
      });
      const bands = [];
      if (spec.band) {
        const idx = spec.band.map((k) => 1 + spec.series.findIndex(([s]) => s === k));
        bands.push({ series: idx, fill: "rgba(44,160,44,0.15)" });
      }
      const axes = [
        { label: "run time, s" },
        { label: spec.unit, scale: "y" },
      ];
      if (spec.unit2) axes.push({ label: spec.unit2, scale: "y2", side: 1, size: 60, grid: { show: false } });
      const group = this;
      const opts = {
        title: spec.title,
        width,
        height: 220,
        series,
        bands,
        axes,
        scales: { x: { time: false } },
        cursor: {
          sync: { key: "run", setSeries: false },
          bind: {
            dblclick: () => () => { group.reset(); return null; },
          },
        },
        hooks: {
          setSelect: [(u) => {
            if (u.select.width < 5) return;
            const min = u.posToVal(u.select.left, "x");
            const max = u.posToVal(u.select.left + u.select.width, "x");
            u.setSelect({ left: 0, width: 0, top: 0, height: 0 }, false);
            group.zoom(min, max);
          }],
          draw: [(u) => group.drawMarks(u)],
        },
      };
      opts.cursor.drag = { x: true, y: false, setScale: false };
      const cols = columns(json, spec.series);
      const u = new uPlot(opts, [cols.x, ...cols.ys], fig);
      fitWidth(u, fig);
      u.flexstate = { spec, cols, received: cols.ys.map((y) => y.filter((v) => v !== null).length) };
      this.plots.push(u);
      window.flexstate.plots.push(u);
    }
    this.full = [json.t_s[0] ?? 0, json.t_s[json.t_s.length - 1] ?? 1];
  }

  setEvents(events, origin, fs) {
    this.events = events.map((e) => ({ t: (e.seq - origin) / fs, label: e.kind === "marker" ? e.text || "marker" : e.kind }));
    this.plots.forEach((u) => u.redraw(false));
  }

  // Flags as a strip along the bottom of each plot, events as labelled vertical lines.
  drawMarks(u) {
    const ctx = u.ctx;
    const cols = u.flexstate && u.flexstate.cols;
    const { left, top, width, height } = u.bbox;
    ctx.save();
    if (cols) {
      const strip = Math.max(4, 6 * devicePixelRatio);
      for (let i = 0; i < cols.t.length; i++) {
        const f = cols.flags[i];
        if (!f) continue;
        const x0 = u.valToPos(cols.t[i], "x", true);
        const x1 = i + 1 < cols.t.length ? u.valToPos(cols.t[i + 1], "x", true) : x0 + 2;
        if (x1 < left || x0 > left + width) continue;
        let k = 0;
        for (const [bit, , color] of FLAGS) {
          if (f & bit) {
            ctx.fillStyle = color;
            ctx.fillRect(x0, top + height - strip * (k + 1), Math.max(1, x1 - x0), strip);
            k++;
          }
        }
      }
    }
    ctx.restore();
    verticalMarks(u, this.events.map((e) => [e.t, e.label]), "rgba(0,0,0,0.45)", [4, 3]);
  }

  zoom(min, max) {
    this.plots.forEach((u) => u.setScale("x", { min, max }));
    this.onZoom(min, max);
  }

  reset() {
    this.zoom(this.full[0], this.full[1]);
  }

  setData(json, keepScale = true) {
    for (const u of this.plots) {
      const cols = columns(json, u.flexstate.spec.series);
      u.flexstate.cols = cols;
      u.flexstate.received = cols.ys.map((y) => y.filter((v) => v !== null).length);
      u.setData([cols.x, ...cols.ys], !keepScale);
    }
  }
}

// Labelled vertical lines across plot `u` at x values `marks` ([x, label] each).
function verticalMarks(u, marks, color, dash) {
  const { ctx } = u;
  const { left, top, width, height } = u.bbox;
  ctx.save();
  ctx.strokeStyle = color;
  ctx.fillStyle = color;
  ctx.font = `${11 * devicePixelRatio}px sans-serif`;
  ctx.setLineDash(dash);
  for (const [t, label] of marks) {
    const x = u.valToPos(t, "x", true);
    if (x < left - 1 || x > left + width + 1) continue;
    ctx.beginPath();
    ctx.moveTo(x, top);
    ctx.lineTo(x, top + height);
    ctx.stroke();
    ctx.fillText(label, x + 3, top + 12 * devicePixelRatio);
  }
  ctx.restore();
}

function legendOfFlags() {
  const p = el("p", { class: "flags-legend" });
  p.append("Marks along the bottom of each plot: ");
  for (const [, name, color] of FLAGS) {
    const sw = el("span", { class: "swatch" });
    sw.style.background = color;
    p.append(sw, ` ${name}  `);
  }
  p.append(" — dashed lines: events (pick, drop, markers).");
  return p;
}

function describe(json) {
  if (!json.decimated) return `${json.samples} samples in view, every sample`;
  return `${json.samples} samples in view, ${json.t_s.length} buckets (min/max each)` +
    (json.overview ? " from the chunks' overviews; zoom in for the estimated outputs" : "");
}

function plotWidth() {
  const main = $("main");
  return Math.max(200, Math.min(4000, Math.round((main ? main.clientWidth : 1000) * devicePixelRatio)));
}

// ---------- pages ----------

async function runsPage() {
  const form = $("#filters");
  const robots = await api("/api/v1/robots?limit=500");
  const sel = form.elements.robot_id;
  for (const r of robots.items) sel.append(el("option", { value: r.id, text: r.id }));
  let timer = null;
  async function load() {
    const q = new URLSearchParams();
    const f = form.elements;
    if (f.robot_id.value) q.set("robot_id", f.robot_id.value);
    if (f.label.value) q.set("label", f.label.value);
    if (f.status.value) q.set("status", f.status.value);
    if (f.from.value) q.set("from_ms", String(Date.parse(f.from.value)));
    if (f.to.value) q.set("to_ms", String(Date.parse(f.to.value) + 86400000));
    q.set("limit", "200");
    const list = await api(`/api/v1/runs?${q}`);
    const body = $("#runs tbody");
    body.replaceChildren();
    let open = false;
    for (const r of list.items) {
      const s = r.summary || {};
      open = open || r.status === "open";
      const box = el("input", { type: "checkbox", value: r.id, "aria-label": `compare ${r.id}` });
      const runLink = link(`/runs/${encodeURIComponent(r.id)}`, r.id.length > 12 ? `${r.id.slice(0, 12)}…` : r.id);
      runLink.title = r.id;
      const runCell = el("span", {}, runLink);
      if (r.status === "open") runCell.append(" ", link(`/runs/${encodeURIComponent(r.id)}/live`, "live"));
      const dur = r.ended_at_ms ? (r.ended_at_ms - r.started_at_ms) / 1000 : r.samples / r.sample_rate_hz;
      body.append(row([
        box, runCell, el("span", { class: "label", text: r.label }), r.status,
        link(`/robots/${encodeURIComponent(r.robot_id)}`, `${r.robot_id} r${r.robot_revision}`),
        link(`/banks/${encodeURIComponent(r.bank_id)}`, `${r.bank_id} r${r.bank_revision}`),
        when(r.started_at_ms), num(dur, 1), String(r.samples),
        num(s.cycle_time_s), num(s.worst_settle_time_s), num(s.residual_vibration_rms_m_s2), num(s.final_payload_kg),
      ]));
    }
    setStatus(`${list.items.length} runs${open ? "; open runs refresh every 2 s" : ""}`);
    clearTimeout(timer);
    if (open) timer = setTimeout(() => load().catch((e) => setStatus(e.message)), 2000);
  }
  form.addEventListener("submit", (e) => { e.preventDefault(); load().catch((err) => setStatus(err.message)); });
  $("#compare-selected").addEventListener("click", () => {
    const ids = [...document.querySelectorAll("#runs tbody input:checked")].map((b) => b.value);
    if (ids.length >= 2) location.href = `/compare?runs=${ids.map(encodeURIComponent).join(",")}`;
    else setStatus("Select two or more runs to compare.");
  });
  await load();
}

async function runPage() {
  const id = encodeURIComponent(pageId);
  const run = await api(`/api/v1/runs/${id}`);
  const summary = $("#summary");
  const s = run.summary || {};
  summary.append(el("p", { text:
    `${run.status} · robot ${run.robot_id} r${run.robot_revision} · bank ${run.bank_id} r${run.bank_revision} · ` +
    `${run.samples} samples at ${run.sample_rate_hz} Hz · label “${run.label}” · mean cycle ${num(s.cycle_time_s)} s · ` +
    `residual ${num(s.residual_vibration_rms_m_s2)} m/s² RMS · final payload ${num(s.final_payload_kg)} kg` }));
  $("#csv").href = `/api/v1/runs/${id}/export.csv`;
  if (run.status === "open") {
    const l = $("#live-link");
    l.href = `/runs/${id}/live`;
    l.hidden = false;
  }
  const width = plotWidth();
  const first = await series(`/api/v1/runs/${id}/series?width=${width}`);
  const plots = $("#plots");
  plots.append(legendOfFlags());
  plots.append(el("p", { class: "hint", text: "Candidate weights are not stored with the estimates, so no weight strip is drawn." }));
  let pending = 0;
  const group = new PlotGroup(plots, runPlots(run.sensor_layout), first, async (min, max) => {
    const origin = first.origin_seq ?? 0;
    const from = origin + Math.max(0, Math.floor(min * run.sample_rate_hz));
    const to = origin + Math.ceil(max * run.sample_rate_hz);
    const ticket = ++pending;
    const json = await series(`/api/v1/runs/${id}/series?from_seq=${from}&to_seq=${to}&width=${plotWidth()}`);
    if (ticket !== pending) return;
    group.setData(json, true);
    setStatus(describe(json));
  });
  const events = await api(`/api/v1/runs/${id}/events`);
  group.setEvents(events, first.origin_seq ?? 0, run.sample_rate_hz);
  setStatus(describe(first));
  await movesSection(id);
  await derivedSection(id);
}

// The runs derived from this one (its shadow banks and replays), with the compare page's
// overlay of them all.
async function derivedSection(id) {
  const page = await api(`/api/v1/runs?source_run_id=${id}&limit=100`);
  const items = page.items || [];
  if (!items.length) return;
  const list = $("#derived-list");
  for (const r of items) {
    list.append(el("li", {}, link(`/runs/${encodeURIComponent(r.id)}`, r.id),
      ` · bank ${r.bank_id} r${r.bank_revision} · ${r.status} · ${r.label}`));
  }
  $("#derived-compare").href = `/compare?runs=${[pageId, ...items.map((r) => r.id)].map(encodeURIComponent).join(",")}`;
  $("#derived").hidden = false;
}

async function movesSection(id) {
  const report = await api(`/api/v1/runs/${id}/cycles`);
  const body = $("#moves tbody");
  for (const m of report.moves) {
    body.append(row([String(m.index + 1), num(m.from_m), num(m.to_m), num(m.motion_time_s), num(m.settle_time_s),
      num(m.residual_rms_m_s2), num(m.residual_peak_m_s2), num(m.payload_at_end_kg)]));
  }
  $("#moves-bars").append(barsSvg(report.moves));
}

// Per move, the residual vibration as bars against the settle threshold, and the settle time.
function barsSvg(moves) {
  const NS = "http://www.w3.org/2000/svg";
  const W = 760, H = 200, pad = 44, n = Math.max(1, moves.length);
  const maxR = Math.max(SETTLE_THRESHOLD * 1.5, ...moves.map((m) => m.residual_rms_m_s2 || 0));
  const svg = document.createElementNS(NS, "svg");
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.setAttribute("role", "img");
  svg.setAttribute("class", "bars");
  const title = document.createElementNS(NS, "title");
  title.textContent = "Residual vibration (RMS tip acceleration, m/s²) per move against the 0.5 m/s² settle threshold";
  svg.append(title);
  const add = (tag, attrs, text) => {
    const e = document.createElementNS(NS, tag);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    svg.append(e);
    return e;
  };
  const y = (v) => H - pad - (v / maxR) * (H - 2 * pad);
  const bw = (W - 2 * pad) / n;
  moves.forEach((m, i) => {
    const v = m.residual_rms_m_s2 || 0;
    add("rect", { x: pad + i * bw + 4, y: y(v), width: Math.max(2, bw - 8), height: H - pad - y(v),
      fill: v > SETTLE_THRESHOLD ? "#d62728" : "#1f77b4" });
    add("text", { x: pad + i * bw + bw / 2, y: H - pad + 14, "text-anchor": "middle", "font-size": 11 }, String(m.index + 1));
    add("text", { x: pad + i * bw + bw / 2, y: y(v) - 3, "text-anchor": "middle", "font-size": 10 },
      m.settle_time_s == null ? "unsettled" : `${m.settle_time_s.toFixed(2)} s`);
  });
  add("line", { x1: pad, x2: W - pad, y1: y(SETTLE_THRESHOLD), y2: y(SETTLE_THRESHOLD), stroke: "#333", "stroke-dasharray": "6 4" });
  add("text", { x: W - pad, y: y(SETTLE_THRESHOLD) - 4, "text-anchor": "end", "font-size": 11 }, "settle threshold 0.5 m/s²");
  add("line", { x1: pad, x2: pad, y1: pad / 2, y2: H - pad, stroke: "#333" });
  add("text", { x: 4, y: pad / 2 - 4, "font-size": 11 }, "residual RMS, m/s² (label: settle time)");
  add("text", { x: W / 2, y: H - 6, "text-anchor": "middle", "font-size": 11 }, "move");
  return svg;
}

async function livePage() {
  const id = encodeURIComponent(pageId);
  const run = await api(`/api/v1/runs/${id}`);
  const current = $("#current");
  const view = { seconds: 10 };
  let group = null;
  let buffer = null; // a SeriesJson grown with each update, trimmed to the last `seconds`
  const show = (json) => {
    const last = json.t_s.length - 1;
    const sig = Object.fromEntries(json.signals.map((s) => [s.key, s]));
    const flags = FLAGS.filter(([bit]) => (json.flags[last] || 0) & bit).map(([, n]) => n);
    window.flexstate.latestSeq = json.to_seq;
    current.replaceChildren(
      el("p", { text: `latest seq ` }, el("output", { id: "latest-seq", text: String(json.to_seq) }),
        ` · payload ${num(sig.payload_kg && sig.payload_kg.max[last])} kg` +
        ` ± ${num(sig.payload_high_kg && sig.payload_kg && sig.payload_high_kg.max[last] - sig.payload_kg.max[last])} kg` +
        ` · flags: ${flags.length ? flags.join(", ") : "none"}`));
  };
  const append = (json) => {
    if (!buffer || json.samples === 0) {
      buffer = buffer || json;
      return;
    }
    buffer.t_s.push(...json.t_s);
    buffer.seq.push(...json.seq);
    buffer.flags.push(...json.flags);
    buffer.count.push(...json.count);
    buffer.decimated = buffer.decimated || json.decimated;
    json.signals.forEach((s, k) => {
      buffer.signals[k].min.push(...s.min);
      buffer.signals[k].max.push(...s.max);
    });
    const cut = buffer.t_s.findIndex((t) => t >= json.t_s[json.t_s.length - 1] - view.seconds);
    if (cut > 0) {
      for (const a of [buffer.t_s, buffer.seq, buffer.flags, buffer.count]) a.splice(0, cut);
      for (const s of buffer.signals) { s.min.splice(0, cut); s.max.splice(0, cut); }
    }
    buffer.to_seq = json.to_seq;
  };
  const source = new EventSource(`/api/v1/runs/${id}/live?width=200`);
  source.addEventListener("series", (ev) => {
    const json = JSON.parse(ev.data);
    append(json);
    if (!group) {
      $("#plots").append(legendOfFlags());
      group = new PlotGroup($("#plots"), runPlots(run.sensor_layout), buffer, () => {});
    } else {
      // Decimated updates trace min then max per bucket; raw ones one point each.
      buffer.decimated = true;
      group.setData(buffer, false);
    }
    show(json);
    setStatus(`streaming; the plots follow the last ${view.seconds} s`);
  });
  source.addEventListener("end", (ev) => {
    source.close();
    setStatus(`run ${ev.data}`);
    current.append(el("p", {}, link(`/runs/${id}`, "See the whole run")));
  });
  source.onerror = () => {
    if (source.readyState === EventSource.CLOSED) setStatus("the live feed closed");
  };
  window.addEventListener("pagehide", () => source.close());
}

async function comparePage() {
  const form = $("#pick");
  const params = new URLSearchParams(location.search);
  const ids = (params.get("runs") || "").split(",").map((s) => s.trim()).filter(Boolean);
  form.elements.runs.value = ids.join(",");
  form.addEventListener("submit", (e) => {
    e.preventDefault();
    location.search = `?runs=${form.elements.runs.value.split(",").map((s) => encodeURIComponent(s.trim())).filter(Boolean).join(",")}`;
  });
  if (ids.length < 2) {
    setStatus("Give two or more run ids (or pick them on the runs page).");
    return;
  }
  const reports = await Promise.all(ids.map((r) => api(`/api/v1/runs/${encodeURIComponent(r)}/cycles`)));
  const runs = await Promise.all(ids.map((r) => api(`/api/v1/runs/${encodeURIComponent(r)}`)));
  const moves = Math.max(...reports.map((r) => r.moves.length));
  const head = el("tr", {}, el("th", { scope: "col", text: "Move" }));
  for (const r of ids) {
    head.append(el("th", { scope: "col", text: `${r}: cycle, s` }), el("th", { scope: "col", text: `${r}: residual RMS, m/s²` }));
  }
  $("#compare thead").append(head);
  const cycle = (m) => (m && m.settle_time_s != null ? m.motion_time_s + m.settle_time_s : null);
  for (let i = 0; i < moves; i++) {
    const cells = [String(i + 1)];
    for (const r of reports) cells.push(num(cycle(r.moves[i])), num(r.moves[i] && r.moves[i].residual_rms_m_s2));
    $("#compare tbody").append(row(cells));
  }
  const sum = ["Run mean"];
  for (const r of reports) sum.push(num(r.summary.cycle_time_s), num(r.summary.residual_vibration_rms_m_s2));
  $("#compare tbody").append(row(sum));
  const box = $("#compare-plots");
  const x = Array.from({ length: moves }, (_, i) => i + 1);
  const perMove = (title, unit, f) => {
    const fig = el("figure", { class: "plot" }, el("figcaption", { text: title }));
    box.append(fig);
    const series = [{ label: "move" }, ...ids.map((r, k) => ({ label: `${r} (${unit})`, stroke: COLORS[k % COLORS.length], width: 1.5,
      points: { show: true, size: 7 } }))];
    const data = [x, ...reports.map((r) => x.map((_, i) => f(r.moves[i])))];
    const u = new uPlot({ title, width: Math.min(1200, box.clientWidth || 900), height: 220, series,
      scales: { x: { time: false } }, axes: [{ label: "move", incrs: [1, 2, 5, 10] }, { label: unit }] }, data, fig);
    fitWidth(u, fig);
    u.flexstate = { received: data.slice(1).map((d) => d.filter((v) => v != null).length) };
    window.flexstate.plots.push(u);
  };
  perMove("Cycle time (motion + settle) per move", "s", cycle);
  perMove("Residual vibration per move", "m/s²", (m) => (m ? m.residual_rms_m_s2 : null));
  // Payload traces, each run on its own run time.
  const traces = await Promise.all(ids.map((r) => series(`/api/v1/runs/${encodeURIComponent(r)}/series?width=800`)));
  const fig = el("figure", { class: "plot" }, el("figcaption", { text: "Identified payload" }));
  box.append(fig);
  const xs = [...new Set(traces.flatMap((s) => s.t_s))].sort((a, b) => a - b);
  const data = [xs, ...traces.map((s) => {
    const p = s.signals.find((g) => g.key === "payload_kg");
    const at = new Map(s.t_s.map((t, i) => [t, p.max[i]]));
    return xs.map((t) => (at.has(t) ? at.get(t) : null));
  })];
  const u = new uPlot({ title: "Identified payload", width: Math.min(1200, box.clientWidth || 900), height: 240,
    series: [{ label: "run time, s" }, ...ids.map((r, k) => ({ label: `${r} (kg)`, stroke: COLORS[k % COLORS.length], spanGaps: true }))],
    scales: { x: { time: false } }, axes: [{ label: "run time, s" }, { label: "kg" }] }, data, fig);
  fitWidth(u, fig);
  u.flexstate = { received: data.slice(1).map((d) => d.filter((v) => v != null).length) };
  window.flexstate.plots.push(u);
  setStatus(`${ids.length} runs (${runs.map((r) => r.status).join(", ")})`);
}

async function configsPage(kind) {
  const list = await api(`/api/v1/${kind}?limit=500`);
  const body = $("#configs tbody");
  for (const c of list.items) {
    body.append(row([link(`/${kind}/${encodeURIComponent(c.id)}`, c.id), String(c.revision), when(c.created_at_ms)]));
  }
  setStatus(`${list.items.length} ${kind}`);
}

// Keys whose values differ between two JSON documents, as dotted paths.
function changedKeys(a, b, prefix = "") {
  if (typeof a !== "object" || typeof b !== "object" || a === null || b === null || Array.isArray(a) !== Array.isArray(b)) {
    return JSON.stringify(a) === JSON.stringify(b) ? [] : [prefix || "(all)"];
  }
  const keys = new Set([...Object.keys(a), ...Object.keys(b)]);
  return [...keys].flatMap((k) => changedKeys(a[k], b[k], prefix ? `${prefix}.${k}` : k));
}

async function revisionsTable(kind, id, latest) {
  const first = Math.max(1, latest - 19);
  const docs = await Promise.all(
    Array.from({ length: latest - first + 1 }, (_, i) => api(`/api/v1/${kind}/${id}?revision=${first + i}`)));
  const body = $("#revisions tbody");
  docs.reverse().forEach((d, i) => {
    const prev = docs[i + 1];
    const changed = prev ? changedKeys(prev.config, d.config).join(", ") || "nothing" : d.revision === 1 ? "created" : "(older revisions not shown)";
    body.append(row([`r${d.revision}`, when(d.created_at_ms), changed]));
  });
}

async function robotPage() {
  const id = encodeURIComponent(pageId);
  const doc = await api(`/api/v1/robots/${id}`);
  const model = await api(`/api/v1/robots/${id}/model`);
  const body = $("#modes tbody");
  model.mode_labels.forEach((label, i) => {
    body.append(row([label, num(model.natural_frequencies_hz[i], 2), num(model.damped_frequencies_hz[i], 2),
      num(model.damping_ratios[i], 4), model.frequency_changes && model.frequency_changes[i] != null
        ? `${(model.frequency_changes[i] * 100).toFixed(3)} %` : "—"]));
  });
  const along = await api(`/api/v1/robots/${id}/along-link?points=81`);
  const sensorMarks = (u) => verticalMarks(u, along.sensors.map((s) => [s.location_m, s.id]), "#d62728", []);
  const figure = (box, title, yLabel, names, values) => {
    const fig = el("figure", { class: "plot" }, el("figcaption", { text: title }));
    $(box).append(fig);
    const u = new uPlot({ title, width: Math.min(1000, $("main").clientWidth || 900), height: 260,
      series: [{ label: "position along the link, m" }, ...names.map((n, k) => ({ label: n, stroke: COLORS[k % COLORS.length], width: 1.5 }))],
      scales: { x: { time: false } }, axes: [{ label: "position along the link, m" }, { label: yLabel }],
      hooks: { draw: [sensorMarks] } }, [along.positions_m, ...values], fig);
    fitWidth(u, fig);
    u.flexstate = { received: values.map((v) => v.length) };
    window.flexstate.plots.push(u);
  };
  figure("#shapes", "Mode shapes along the link (normalised displacement; red: the configured sensors)", "displacement, normalised",
    along.mode_shapes.map((m) => m.mode), along.mode_shapes.map((m) => m.displacement));
  figure("#sweep", "Placement sweep: observation quality of one accelerometer along the link", "Q (log10)",
    ["observation quality"], [along.sweep.quality.map((q) => (q > 0 ? Math.log10(q) : null))]);
  figure("#sweep", "Each state's singular value along the link (physical rule)", "σ (log10)",
    model.state, along.sweep.per_state_physical.map((r) => r.map((v) => (v > 0 ? Math.log10(v) : null))));
  await revisionsTable("robots", id, doc.latest_revision);
  setStatus(`revision ${doc.revision} of ${doc.latest_revision}; ${model.mode_labels.length} modes`);
}

async function bankPage() {
  const id = encodeURIComponent(pageId);
  const doc = await api(`/api/v1/banks/${id}`);
  const settings = $("#settings tbody");
  for (const [k, v] of Object.entries(doc.config)) settings.append(row([k, typeof v === "object" ? JSON.stringify(v) : String(v)]));
  const robots = await api("/api/v1/robots?limit=500");
  const sel = $("#robot-pick").elements.robot;
  for (const r of robots.items) sel.append(el("option", { value: r.id, text: r.id }));
  const show = async () => {
    if (!sel.value) { setStatus("No robot to check the bank against."); return; }
    setStatus(`building the bank for ${sel.value}…`);
    const d = await api(`/api/v1/banks/${id}/design?robot=${encodeURIComponent(sel.value)}`);
    const head = el("tr");
    for (const a of d.axes) head.append(el("th", { scope: "col", text: a.key }));
    head.append(el("th", { scope: "col", text: "closed-loop |λ|max" }), el("th", { scope: "col", text: `within ${num(d.radius_bound, 4)}` }));
    $("#candidates thead").replaceChildren(head);
    const body = $("#candidates tbody");
    body.replaceChildren();
    for (const c of d.candidates) {
      body.append(row([...c.values.map((v) => num(v, 4)), num(c.closed_loop_radius, 5),
        c.closed_loop_radius == null ? "no scheduling" : c.closed_loop_radius <= d.radius_bound ? "yes" : "NO"]));
    }
    setStatus(`${d.candidates.length} candidates on ${sel.value}` +
      (d.slow_variation_bound != null ? `; slow-variation bound δ = ${num(d.slow_variation_bound, 5)}` : ""));
  };
  sel.addEventListener("change", () => show().catch((e) => setStatus(e.message)));
  await show();
}

const PAGES = {
  runs: runsPage, run: runPage, live: livePage, compare: comparePage,
  robots: () => configsPage("robots"), banks: () => configsPage("banks"), robot: robotPage, bank: bankPage,
};

if (PAGES[page]) {
  PAGES[page]()
    .then(() => { window.flexstate.ready = true; })
    .catch((e) => { setStatus(e.message); window.flexstate.error = e.message; });
}
