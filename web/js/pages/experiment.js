// One experiment, compared as the paper's Fig. 4: converged-iteration bars, normalized-return bars with
// max-min boxes over seeds, return curves as a mean line in a min-max band, and disturbance heatmaps.

import { get, withQuery } from "../api.js";
import { bandChart, barChart, colorOf, heatmap, purge } from "../charts.js";
import { cancelJob, jobTable, openInViewer, smoothingControl } from "../components.js";
import { on } from "../events.js";
import { ACTIVE_STATES, fmtNumber, fmtTime, h, throttle, fill } from "../format.js";
import { stateStrip } from "./experiments.js";


/** Seeds of one method as bar rows: mean, min, max and the per-seed values of `field`. */
function barRows(summary, field) {
  return Object.entries(summary.methods || {}).map(([method, m]) => {
    const agg = m[field] || {};
    const seeds = (m.runs || []).map((r) => ({ seed: r.seed, value: r[field] }));
    const vals = seeds.map((s) => s.value).filter((v) => v !== null && v !== undefined && Number.isFinite(v));
    return {
      method,
      value: agg.mean ?? (vals.length ? vals.reduce((a, b) => a + b, 0) / vals.length : null),
      min: agg.min ?? (vals.length ? Math.min(...vals) : null),
      max: agg.max ?? (vals.length ? Math.max(...vals) : null),
      seeds,
    };
  });
}

/**
 * Disturbance grids from the summary (or from its runs' eval.json), as [{title, x, y, z}].
 * Accepts {method: {force_norms, torque_norms, success}} or lists of such with a `method` field.
 */
export function heatmapsOf(summary) {
  const out = [];
  const push = (title, d) => {
    if (!d || typeof d !== "object") return;
    const y = d.force_norms || d.forces || d.force || d.y;
    const x = d.torque_norms || d.torques || d.torque || d.x;
    const z = d.success || d.success_rate || d.z || d.grid;
    if (Array.isArray(x) && Array.isArray(y) && Array.isArray(z)) out.push({ title, x, y, z });
  };
  const top = summary.heatmaps || summary.disturbances;
  if (Array.isArray(top)) top.forEach((d, i) => push(d.method || d.title || `grid ${i + 1}`, d));
  else if (top && typeof top === "object") for (const [m, d] of Object.entries(top)) push(m, d);
  if (!out.length) {
    for (const [method, m] of Object.entries(summary.methods || {})) {
      for (const r of m.runs || []) {
        const d = r.eval && (r.eval.disturbances || r.eval.disturbance || r.eval.heatmap);
        if (d) push(`${method} · seed ${r.seed}`, d);
      }
    }
  }
  return out;
}

// eval.json bookkeeping, not results (spreads over seeds are shown as min-max instead of the per-run std).
const SKIP_EVAL = new Set(["seed", "iteration", "episodes"]);

/** Numeric top-level eval.json values of each run, as {keys, rows: [{method, stats: {key: {mean, min, max, n}}}]}. */
export function evalTable(summary) {
  const keys = new Set();
  const rows = [];
  for (const [method, m] of Object.entries(summary.methods || {})) {
    const values = {};
    for (const r of m.runs || []) {
      for (const [k, v] of Object.entries(r.eval || {})) {
        if (typeof v !== "number" || !Number.isFinite(v) || SKIP_EVAL.has(k) || k.endsWith("_std")) continue;
        keys.add(k);
        (values[k] ||= []).push(v);
      }
    }
    const stats = {};
    for (const [k, vs] of Object.entries(values)) {
      stats[k] = { mean: vs.reduce((a, b) => a + b, 0) / vs.length, min: Math.min(...vs), max: Math.max(...vs), n: vs.length };
    }
    rows.push({ method, stats });
  }
  return { keys: [...keys].sort((a, b) => (a === "success_rate" ? -1 : b === "success_rate" ? 1 : a.localeCompare(b))), rows };
}

export async function render(root, { experimentId }) {
  const page = h("section.page");
  root.append(page);
  let exp;
  try {
    exp = await get(`/api/experiments/${experimentId}`);
  } catch (err) {
    page.append(h("div.error-box", err.status === 404 ? "No such experiment." : err.message));
    return;
  }

  const smooth = smoothingControl("input#exp-smoothing", "output", (v) => {
    smoothing = v;
    drawCurves();
  });
  let smoothing = smooth.value;
  let summary = null;
  let jobs = [];

  const head = h("div");
  const convergedEl = h("div.chart.chart-tall#converged-chart");
  const normalizedEl = h("div.chart.chart-tall#normalized-chart");
  const curvesEl = h("div.chart.chart-wide#curves-chart");
  const summaryTable = h("div.card.flush");
  const heatmapsHost = h("div");
  const evalHost = h("div");
  const summaryNote = h("div.muted.note");
  const viewerHost = h("div.card.viewer-pick#viewer-pick", { hidden: true });
  let viewerSeed = null;
  let viewerSig = "";
  const viewerOff = new Set(); // methods the user unticked
  const table = jobTable({ empty: "This experiment has no jobs." });
  // The curve chart compares the summary's return by default; any other metric (or the individual seeds)
  // is aggregated here from each run's downsampled series.
  let curveKey = "";
  let showSeeds = false;
  let keysLoaded = false;
  const runSeries = new Map(); // run_id -> {iterations, values} of curveKey
  const keySelect = h(
    "select#curve-key",
    {
      onchange: (ev) => {
        curveKey = ev.target.value;
        runSeries.clear();
        drawCurves(); // drop the previous metric's seeds at once: never show them under the new name
        refreshCurves();
      },
    },
    h("option", { value: "" }, "return"),
  );
  const seedsBox = h("input#show-seeds", {
    type: "checkbox",
    onchange: (ev) => {
      showSeeds = ev.target.checked;
      refreshCurves();
    },
  });

  page.append(
    head,
    h("h2.section", "Comparison over seeds ", h("span.muted.small", "(Fig. 4)")),
    summaryNote,
    h(
      "div.fig-grid",
      h("div.card.chart-card", h("div.chart-title", "Converged iteration"), h("div.chart-sub", "first iteration reaching 99% of the final mean return; dots are seeds"), convergedEl),
      h("div.card.chart-card", h("div.chart-title", "Normalized return"), h("div.chart-sub", "bars: mean over seeds; boxes: max-min range"), normalizedEl),
    ),
    h(
      "div.card.chart-card",
      h(
        "div.chart-head",
        h("div", h("div.chart-title", "Learning curves"), h("div.chart-sub", "mean over seeds, band from min to max")),
        h("label.filter.inline", h("span", "Metric"), keySelect),
        h("label.check.inline", seedsBox, h("span", "seeds")),
        h(
          "label.slider",
          h("span", "Smoothing"),
          smooth.input,
          smooth.output,
        ),
      ),
      curvesEl,
    ),
    summaryTable,
    viewerHost,
    evalHost,
    heatmapsHost,
    h("h2.section", "Jobs"),
    h("div.card.flush", table.el),
  );

  function renderHead() {
    document.title = `${exp.name} · experiment #${exp.id} — mhit`;
    const states = {};
    for (const j of jobs) states[j.state] = (states[j.state] || 0) + 1;
    const active = jobs.filter((j) => ACTIVE_STATES.has(j.state) && j.state !== "cancelling");
    fill(head, h(
        "div.page-head",
        h(
          "div",
          h("div.crumbs", h("a", { href: "#/experiments" }, "Experiments"), ` / #${exp.id}`),
          h("h1", exp.name, " ", h("span.muted", `· ${exp.motion}`)),
        ),
        h(
          "div.head-actions",
          h("a.btn.btn-ghost", { href: `#/jobs?experiment_id=${exp.id}` }, "Jobs list"),
          active.length
            ? h(
                "button.btn.btn-danger#cancel-all",
                {
                  type: "button",
                  onclick: async (ev) => {
                    if (!confirm(`Cancel ${active.length} active jobs of this experiment?`)) return;
                    ev.target.disabled = true;
                    for (const j of active) {
                      const u = await cancelJob(j);
                      if (u) onJob(u);
                    }
                  },
                },
                `Cancel ${active.length} active`,
              )
            : null,
        ),
      ),
      h(
        "div.card.meta",
        h("div.meta-item", h("span.k", "Methods"), h("span.v", (exp.methods || []).map((m) => h(`span.method.method-${m}`, m)))),
        h("div.meta-item", h("span.k", "Seeds"), h("span.v", exp.seeds)),
        exp.iterations ? h("div.meta-item", h("span.k", "Iterations"), h("span.v", exp.iterations)) : null,
        exp.srb_iterations ? h("div.meta-item", h("span.k", "SRB iterations"), h("span.v", exp.srb_iterations)) : null,
        h("div.meta-item", h("span.k", "Created"), h("span.v", fmtTime(exp.created_at))),
        h("div.meta-item.wide", h("span.k", `Jobs ${jobs.filter((j) => !ACTIVE_STATES.has(j.state)).length}/${jobs.length} done`), stateStrip(states, jobs.length)),
      ),
    );
  }

  // "Open in 3D viewer": the chosen methods of one seed side by side (POST /api/viewer), when the server
  // runs the built-in viewer (its jobs' viewer_url is the API path that opens a run).
  function drawViewerPicker() {
    const runs = runsOf();
    const builtIn = jobs.some((j) => String(j.viewer_url || "").startsWith("/api/"));
    const sig = JSON.stringify([builtIn, runs.map((r) => [r.method, r.seed, r.run_id])]);
    if (sig === viewerSig) return; // redraw only when the runs change (keeps the user's selection open)
    viewerSig = sig;
    viewerHost.hidden = !builtIn || !runs.length;
    if (viewerHost.hidden) return;
    const methods = Object.keys(summary.methods || {});
    const seeds = [...new Set(runs.map((r) => r.seed))].sort((a, b) => a - b);
    if (viewerSeed === null || !seeds.includes(viewerSeed)) viewerSeed = seeds[0];
    const msg = h("div#viewer-pick-msg");
    const chosen = () =>
      methods
        .filter((m) => !viewerOff.has(m))
        .map((m) => runs.find((r) => r.method === m && r.seed === viewerSeed))
        .filter(Boolean);
    const button = h(
      "button.btn.btn-primary#viewer-compare",
      {
        type: "button",
        onclick: () => {
          const ids = chosen().map((r) => r.run_id);
          if (!ids.length) {
            fill(msg, h("div.error-box", "Tick at least one method."));
            return;
          }
          openInViewer("/api/viewer", { run_ids: ids }, {
            button,
            onStart: () => fill(msg),
            onError: (err) => fill(msg, h("div.error-box#viewer-error", `3D viewer: ${err.message}`)),
          });
        },
      },
      "Open in 3D viewer ↗",
    );
    fill(
      viewerHost,
      h("div.chart-title", "3D viewer"),
      h("div.chart-sub", "the chosen methods of one seed side by side, from the same start state (SRB lane of the first)"),
      h(
        "div.chart-head",
        h(
          "label.filter.inline",
          h("span", "Seed"),
          h(
            "select#viewer-seed",
            { onchange: (ev) => (viewerSeed = Number(ev.target.value)) },
            seeds.map((sd) => h("option", { value: String(sd), selected: sd === viewerSeed }, String(sd))),
          ),
        ),
        methods.map((m) =>
          h(
            "label.check.inline",
            h("input", {
              type: "checkbox",
              checked: !viewerOff.has(m),
              dataset: { method: m },
              onchange: (ev) => (ev.target.checked ? viewerOff.delete(m) : viewerOff.add(m)),
            }),
            h(`span.method.method-${m}`, m),
          ),
        ),
        button,
      ),
      msg,
    );
  }

  const runsOf = () => {
    const out = [];
    for (const [method, m] of Object.entries(summary?.methods || {})) for (const r of m.runs || []) out.push({ method, ...r });
    return out;
  };

  async function loadKeys() {
    const first = runsOf().find((r) => r.iterations_done > 0);
    if (keysLoaded || !first) return;
    try {
      const m = await get(withQuery(`/api/runs/${first.run_id}/metrics`, { max_points: 2 }));
      const keys = (m.keys || []).filter((k) => k !== summary.return_key);
      fill(keySelect, h("option", { value: "" }, summary.return_key || "return"), keys.map((k) => h("option", { value: k, selected: k === curveKey }, k)));
      keysLoaded = true;
    } catch {
      /* keep the return only */
    }
  }

  /** Fetch every run's series of the chosen metric (the summary's return key when none is chosen). */
  async function loadRunSeries() {
    const key = curveKey || summary?.return_key;
    if (!key) return;
    await Promise.all(
      runsOf().map(async (r) => {
        try {
          const m = await get(withQuery(`/api/runs/${r.run_id}/metrics`, { keys: key, max_points: 500 }));
          if ((curveKey || summary?.return_key) !== key) return; // a load for a metric no longer chosen
          runSeries.set(r.run_id, { iterations: m.iterations || [], values: (m.series || {})[key] || [] });
        } catch {
          runSeries.delete(r.run_id);
        }
      }),
    );
  }

  /** Mean, min and max over seeds at every iteration any seed reached, as the server's summary does. */
  function aggregate() {
    const curves = {};
    const byMethod = {};
    for (const r of runsOf()) {
      const sr = runSeries.get(r.run_id);
      if (!sr) continue;
      (byMethod[r.method] ||= []).push(sr);
    }
    for (const [method, list] of Object.entries(byMethod)) {
      const at = new Map();
      for (const sr of list) {
        sr.iterations.forEach((it, i) => {
          const v = sr.values[i];
          if (v === null || v === undefined || !Number.isFinite(v)) return;
          if (!at.has(it)) at.set(it, []);
          at.get(it).push(v);
        });
      }
      const its = [...at.keys()].sort((a, b) => a - b);
      curves[method] = {
        iterations: its,
        mean: its.map((it) => at.get(it).reduce((a, b) => a + b, 0) / at.get(it).length),
        min: its.map((it) => Math.min(...at.get(it))),
        max: its.map((it) => Math.max(...at.get(it))),
      };
    }
    return curves;
  }

  async function refreshCurves() {
    if (curveKey || showSeeds) await loadRunSeries();
    drawCurves();
  }

  function drawCurves() {
    if (!summary) return;
    const curves = curveKey ? aggregate() : summary.curves || {};
    const seeds = {};
    if (showSeeds) {
      for (const r of runsOf()) {
        const sr = runSeries.get(r.run_id);
        if (sr) (seeds[r.method] ||= []).push({ seed: r.seed, x: sr.iterations, y: sr.values });
      }
    }
    bandChart(curvesEl, curves, { smoothing, seeds, yTitle: curveKey || summary.return_key || "return" }).catch(
      (e) => (curvesEl.textContent = e.message),
    );
  }

  function drawSummary() {
    if (!summary) return;
    const methods = Object.keys(summary.methods || {});
    summaryNote.textContent = summary.return_key
      ? `Return key: ${summary.return_key}${summary.final_window ? ` · final value: ${summary.final_window}` : ""}`
      : "No return curves yet: bars and curves fill in as runs report metrics.";
    barChart(convergedEl, barRows(summary, "converged_iteration"), { yTitle: "iteration", format: ".0f" }).catch((e) => (convergedEl.textContent = e.message));
    barChart(normalizedEl, barRows(summary, "normalized_return"), { yTitle: "normalized return", box: true }).catch((e) => (normalizedEl.textContent = e.message));
    loadKeys();
    refreshCurves();

    const rows = [];
    methods.forEach((method, i) => {
      const m = summary.methods[method];
      const nr = m.normalized_return || {};
      const range = nr.max !== null && nr.max !== undefined && nr.min !== null && nr.min !== undefined ? nr.max - nr.min : null;
      rows.push(
        h(
          "tr.method-row",
          h("td", h("span.swatch", { style: `background:${colorOf(method, i)}` }), h("strong", method)),
          h("td.num", `${(m.runs || []).length}`),
          h("td.num", fmtNumber(m.converged_iteration?.mean, 1)),
          h("td.num", fmtNumber(m.final_return?.mean)),
          h("td.num", fmtNumber(nr.mean)),
          h("td.num", fmtNumber(range, 4)),
          h(
            "td",
            (m.runs || []).map((r) =>
              h(
                "a.seed-chip",
                { href: `#/runs/${r.run_id}`, title: `seed ${r.seed}: ${r.state}, ${r.iterations_done ?? 0} iterations` },
                h(`span.dot.state-${r.state}`),
                `s${r.seed}`,
              ),
            ),
          ),
        ),
      );
    });
    fill(summaryTable, methods.length
        ? h(
            "table.table#summary-table",
            h(
              "thead",
              h("tr", ["method", "runs", "converged it. (mean)", "final return (mean)", "normalized return (mean)", "max-min range", "seeds"].map((c) => h("th", c))),
            ),
            h("tbody", rows),
          )
        : h("div.empty", "No runs yet."),
    );

    drawViewerPicker();

    const ev = evalTable(summary);
    fill(
      evalHost,
      ev.keys.length
        ? [
            h("h2.section", "Final evaluation ", h("span.muted.small", "(eval.json: mean over seeds, min–max)")),
            h(
              "div.card.flush.table-wrap",
              h(
                "table.table#eval-table",
                h("thead", h("tr", h("th", "method"), ev.keys.map((k) => h("th.num", k.replace(/_/g, " "))))),
                h(
                  "tbody",
                  ev.rows.map((r, i) =>
                    h(
                      "tr",
                      h("td", h("span.swatch", { style: `background:${colorOf(r.method, i)}` }), h("strong", r.method)),
                      ev.keys.map((k) => {
                        const st = r.stats[k];
                        return h(
                          "td.num",
                          st ? [fmtNumber(st.mean), st.n > 1 && st.max > st.min ? h("span.muted.small", ` ${fmtNumber(st.min)}–${fmtNumber(st.max)}`) : null] : "–",
                        );
                      }),
                    ),
                  ),
                ),
              ),
            ),
          ]
        : null,
    );

    const maps = heatmapsOf(summary);
    if (!maps.length) {
      fill(heatmapsHost, );
      return;
    }
    const grid = h("div.heatmap-grid");
    fill(heatmapsHost, h("h2.section", "Robustness to disturbances"), h("div.chart-sub", "success rate per force and torque norm (100 directions each)"), grid);
    for (const m of maps) {
      const el = h("div.chart.chart-tall");
      grid.append(h("div.card.chart-card.heatmap-card", h("div.chart-title", m.title), el));
      heatmap(el, { ...m, title: undefined }).catch((e) => (el.textContent = e.message));
    }
  }

  async function loadSummary() {
    try {
      summary = await get(`/api/experiments/${exp.id}/summary`);
      drawSummary();
    } catch (err) {
      summaryNote.textContent = `Summary: ${err.message}`;
    }
  }

  async function loadJobs() {
    try {
      const page = await get(withQuery("/api/jobs", { experiment_id: exp.id, limit: 500 }));
      jobs = page.items || [];
      table.setJobs(jobs);
      renderHead();
      if (summary) drawViewerPicker();
    } catch (err) {
      summaryNote.textContent = `Jobs: ${err.message}`;
    }
  }

  const summarySoon = throttle(loadSummary, 3000);
  function onJob(j) {
    const i = jobs.findIndex((x) => x.id === j.id);
    if (i < 0) return;
    jobs[i] = { ...jobs[i], ...j };
    table.update(jobs[i]);
    renderHead();
    summarySoon();
  }
  const offJob = on("job", (j) => {
    if (j.experiment_id === exp.id) {
      if (!jobs.some((x) => x.id === j.id)) loadJobs();
      onJob(j);
    }
  });
  const offMetrics = on("metrics", (ev) => {
    if (jobs.some((j) => j.run_id === ev.run_id)) summarySoon();
  });
  const offReconnect = on("reconnect", () => {
    loadJobs();
    loadSummary();
  });

  renderHead();
  await Promise.all([loadJobs(), loadSummary()]);

  return () => {
    offJob();
    offMetrics();
    offReconnect();
    table.destroy();
    for (const el of [convergedEl, normalizedEl, curvesEl]) purge(el);
  };
}
