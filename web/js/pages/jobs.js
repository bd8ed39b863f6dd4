// The job list: filters and pagination in the URL, rows updated live from the SSE stream.

import { get, names, withQuery } from "../api.js";
import { jobTable } from "../components.js";
import { on } from "../events.js";
import { STATES, debounce, h, fill } from "../format.js";
import { setQuery } from "../ui.js";

const PAGE_SIZES = [25, 50, 100];

export async function render(root, { query }) {
  const filters = {
    state: query.get("state") || "",
    motion: query.get("motion") || "",
    method: query.get("method") || "",
    experiment_id: query.get("experiment_id") || "",
  };
  let limit = Number(query.get("limit")) || 25;
  let offset = Number(query.get("offset")) || 0;
  let total = 0;

  const select = (name, options, label) =>
    h(
      "label.filter",
      h("span", label),
      h(
        `select#filter-${name}`,
        {
          name,
          onchange: (ev) => {
            filters[name] = ev.target.value;
            offset = 0;
            load();
          },
        },
        h("option", { value: "" }, "any"),
        options.map((o) => h("option", { value: o, selected: filters[name] === o }, o)),
      ),
    );

  const stateSel = select("state", STATES, "State");
  const motionSel = select("motion", [], "Motion");
  const methodSel = select("method", [], "Method");
  const expInput = h("input#filter-experiment", {
    type: "number",
    min: "1",
    placeholder: "any",
    value: filters.experiment_id,
    onchange: (ev) => {
      filters.experiment_id = ev.target.value;
      offset = 0;
      load();
    },
  });
  const counter = h("span.muted.count");
  const pager = h("div.pager");
  const table = jobTable({ empty: "No jobs match. Submit one with “+ New”.", showExperiment: true });
  const error = h("div.error-box", { hidden: true });

  root.append(
    h(
      "section.page",
      h(
        "div.page-head",
        h("h1", "Jobs ", counter),
        h("a.btn.btn-primary", { href: "#/new" }, "+ New job or sweep"),
      ),
      h(
        "div.card.filters",
        stateSel,
        motionSel,
        methodSel,
        h("label.filter", h("span", "Experiment"), expInput),
        h("button.btn.btn-ghost", { type: "button", onclick: () => reset() }, "Clear filters"),
      ),
      error,
      h("div.card.flush", table.el),
      pager,
    ),
  );

  names()
    .then(({ motions, methods }) => {
      const fill = (label, list, key) => {
        const sel = label.querySelector("select");
        for (const o of list) sel.append(h("option", { value: o, selected: filters[key] === o }, o));
      };
      fill(motionSel, motions, "motion");
      fill(methodSel, methods, "method");
    })
    .catch(() => {});

  function reset() {
    for (const k of Object.keys(filters)) filters[k] = "";
    for (const sel of root.querySelectorAll(".filters select")) sel.value = "";
    expInput.value = "";
    offset = 0;
    load();
  }

  function renderPager() {
    const from = total ? offset + 1 : 0;
    const to = Math.min(offset + limit, total);
    counter.textContent = `${total}`;
    fill(pager, h("span.muted", `${from}–${to} of ${total}`),
      h("button.btn.btn-ghost#prev-page", { type: "button", disabled: offset === 0, onclick: () => go(-1) }, "‹ Prev"),
      h("button.btn.btn-ghost#next-page", { type: "button", disabled: to >= total, onclick: () => go(1) }, "Next ›"),
      h(
        "label.filter",
        h("span", "per page"),
        h(
          "select",
          {
            onchange: (ev) => {
              limit = Number(ev.target.value);
              offset = 0;
              load();
            },
          },
          PAGE_SIZES.map((n) => h("option", { value: n, selected: n === limit }, n)),
        ),
      ),
    );
  }

  function go(dir) {
    offset = Math.max(0, offset + dir * limit);
    load();
  }

  let loading = 0;
  async function load() {
    const seq = ++loading;
    setQuery({ ...filters, limit: limit === 25 ? "" : limit, offset: offset || "" });
    try {
      const page = await get(withQuery("/api/jobs", { ...filters, limit, offset }));
      if (seq !== loading) return;
      total = page.total ?? page.items.length;
      table.setJobs(page.items || []);
      error.hidden = true;
      renderPager();
    } catch (err) {
      if (seq !== loading) return;
      error.textContent = err.message;
      error.hidden = false;
    }
  }

  const reloadSoon = debounce(load, 400);
  const matches = (job) =>
    (!filters.state || job.state === filters.state) &&
    (!filters.motion || job.motion === filters.motion) &&
    (!filters.method || job.method === filters.method) &&
    (!filters.experiment_id || String(job.experiment_id) === String(filters.experiment_id));

  const offJob = on("job", (job) => {
    const shown = table.update(job);
    // A state filter means a row may have to leave or enter the page; a new job enters the first page.
    if ((shown && filters.state && job.state !== filters.state) || (!shown && matches(job) && offset === 0)) reloadSoon();
  });
  const offReconnect = on("reconnect", () => load());

  await load();
  return () => {
    offJob();
    offReconnect();
    table.destroy();
  };
}
