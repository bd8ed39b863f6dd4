// Pieces more than one page uses: the job table with live rows and the cancel action.

import { post } from "./api.js";
import { ACTIVE_STATES, fmtDuration, fmtTime, h, jobDuration, progressBar, stateBadge, fill } from "./format.js";
import { MAX_WEIGHT } from "./smoothing.js";
import { toast } from "./ui.js";

export async function cancelJob(job, button) {
  if (button) button.disabled = true;
  try {
    const updated = await post(`/api/jobs/${job.id}/cancel`);
    toast(`Job ${job.id}: cancel requested`, "ok");
    return updated;
  } catch (err) {
    toast(`Job ${job.id}: ${err.message}`, "error", 6000);
    if (button) button.disabled = false;
    return null;
  }
}

export function cancelButton(job, onUpdated) {
  if (!ACTIVE_STATES.has(job.state) || job.state === "cancelling") return null;
  const btn = h(
    "button.btn.btn-small.btn-danger",
    {
      type: "button",
      title: "Cancel: the trainer finishes its iteration, checkpoints and stops",
      dataset: { action: "cancel", jobId: String(job.id) },
      onclick: async (ev) => {
        ev.preventDefault();
        ev.stopPropagation();
        const updated = await cancelJob(job, btn);
        if (updated && onUpdated) onUpdated(updated);
      },
    },
    "Cancel",
  );
  return btn;
}

const COLUMNS = ["id", "state", "motion", "method", "seed", "progress", "attempt", "priority", "created", "duration", ""];

/**
 * A table of jobs whose rows can be replaced in place when an SSE `job` event arrives.
 * Returns {el, update(job) -> bool (true if the row was shown), setJobs(jobs)}.
 */
export function jobTable({ empty = "No jobs yet.", showExperiment = false } = {}) {
  const tbody = h("tbody");
  const cols = showExperiment ? [...COLUMNS.slice(0, 5), "experiment", ...COLUMNS.slice(5)] : COLUMNS;
  const table = h(
    "table.table.jobs-table",
    h("thead", h("tr", cols.map((c) => h("th", c)))),
    tbody,
  );
  const emptyEl = h("div.empty", empty);
  const el = h("div.table-wrap", table, emptyEl);
  const rows = new Map();

  function row(job) {
    const tr = h(
      `tr.job-row.clickable.row-${job.state}`,
      {
        dataset: { jobId: String(job.id), state: job.state },
        onclick: (ev) => {
          if (ev.target.closest("a,button")) return;
          location.hash = `#/jobs/${job.id}`;
        },
      },
      h("td.mono", h("a", { href: `#/jobs/${job.id}` }, `#${job.id}`)),
      h("td", stateBadge(job.state), job.message && job.state === "failed" ? h("span.msg-icon", { title: job.message }, " ⓘ") : null),
      h("td", job.motion),
      h("td", h(`span.method.method-${job.method}`, job.method)),
      h("td.num", job.seed),
      showExperiment
        ? h("td", job.experiment_id ? h("a", { href: `#/experiments/${job.experiment_id}` }, `#${job.experiment_id}`) : "–")
        : null,
      h("td.progress-cell", progressBar(job)),
      h("td.num", `${job.attempt ?? 1}/${job.max_attempts ?? 1}`),
      h("td.num", job.priority ?? 0),
      h("td.muted", fmtTime(job.created_at)),
      h("td.num.duration", { dataset: { started: job.started_at || "", finished: job.finished_at || "" } }, fmtDuration(jobDuration(job))),
      h(
        "td.actions",
        cancelButton(job, (u) => update(u)),
        // A run can be shown once it has a checkpoint: after its first iteration (or when it finished).
        job.viewer_url && (job.iteration !== null && job.iteration !== undefined || job.state === "succeeded")
          ? viewerControl(job.viewer_url, { cls: "btn-small.btn-ghost" })
          : null,
      ),
    );
    tr._job = job;
    return tr;
  }

  function setJobs(jobs) {
    rows.clear();
    fill(tbody, jobs.map((j) => {
      const tr = row(j);
      rows.set(j.id, tr);
      return tr;
    }));
    emptyEl.hidden = jobs.length > 0;
    table.hidden = jobs.length === 0;
  }

  function update(job) {
    const old = rows.get(job.id);
    if (!old) return false;
    const merged = { ...old._job, ...job };
    const tr = row(merged);
    old.replaceWith(tr);
    rows.set(job.id, tr);
    return true;
  }

  // Running jobs' wall times tick without a server round trip.
  const timer = setInterval(() => {
    for (const tr of rows.values()) {
      if (tr._job.state !== "running" && tr._job.state !== "cancelling") continue;
      const cell = tr.querySelector(".duration");
      if (cell) cell.textContent = fmtDuration(jobDuration(tr._job));
    }
  }, 1000);

  return { el, update, setJobs, rows, destroy: () => clearInterval(timer) };
}

/**
 * Load runs into the service's 3D viewer (`POST endpoint`) and open the viewer's page in a new tab.
 * The tab is opened at the click (popup blockers only allow that) and navigated once the API answers
 * (a first load starts the viewer process: seconds); on an error it is closed and `onError(err)` says why.
 */
export async function openInViewer(endpoint, body, { button, onError, onStart } = {}) {
  if (onStart) onStart();
  const tab = window.open("", "_blank");
  if (tab) {
    tab.document.title = "Opening the 3D viewer…";
    tab.document.body.textContent = "Loading the run into the 3D viewer…";
  }
  const label = button ? button.textContent : "";
  if (button) {
    button.disabled = true;
    button.textContent = "Opening viewer…";
  }
  try {
    const out = await post(endpoint, body);
    if (tab && !tab.closed) {
      tab.opener = null;
      tab.location.href = out.url;
    } else {
      window.open(out.url, "_blank", "noopener");
    }
    return out;
  } catch (err) {
    if (tab) tab.close();
    if (onError) onError(err);
    else toast(`3D viewer: ${err.message}`, "error", 8000);
    return null;
  } finally {
    if (button) {
      button.disabled = false;
      button.textContent = label;
    }
  }
}

/**
 * The job's or run's `viewer_url` as a control: the built-in viewer's API path (`/api/...`, POSTed to load
 * the run) becomes a button, an external viewer's address a plain link.
 */
export function viewerControl(viewerUrl, { id, cls = "btn-ghost", text = "3D ↗", title, onError, onStart } = {}) {
  if (!viewerUrl) return null;
  const tip = title || "Open the run in the 3D viewer (new tab)";
  if (viewerUrl.startsWith("/api/")) {
    const btn = h(`button.btn.${cls}${id ? `#${id}` : ""}`, {
      type: "button",
      title: tip,
      dataset: { action: "viewer" },
      onclick: (ev) => {
        ev.preventDefault();
        ev.stopPropagation();
        openInViewer(viewerUrl, {}, { button: btn, onError, onStart });
      },
    }, text);
    return btn;
  }
  return h(`a.btn.${cls}${id ? `#${id}` : ""}`, { href: viewerUrl, target: "_blank", rel: "noopener", title: tip }, text);
}

const SMOOTH_KEY = "mhit.smoothing";

// The smoothing slider of the curve pages: one weight, remembered across pages and visits (localStorage).
export function smoothingControl(inputSel, outputSel, onChange) {
  let value = Number(localStorage.getItem(SMOOTH_KEY) ?? 0.6);
  if (!Number.isFinite(value)) value = 0.6;
  const output = h(outputSel, value.toFixed(3));
  const input = h(inputSel, {
    type: "range",
    min: "0",
    max: String(MAX_WEIGHT),
    step: "0.001",
    value: String(value),
    oninput: (ev) => {
      value = Number(ev.target.value);
      output.textContent = value.toFixed(3);
      localStorage.setItem(SMOOTH_KEY, String(value));
      onChange(value);
    },
  });
  return { input, output, value };
}
