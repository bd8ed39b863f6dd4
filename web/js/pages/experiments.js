// The experiment (sweep) list.

import { get, withQuery } from "../api.js";
import { on } from "../events.js";
import { STATES, debounce, fmtTime, h, fill } from "../format.js";

export function stateStrip(states, total) {
  const n = total || Object.values(states || {}).reduce((a, b) => a + b, 0);
  if (!n) return h("div.strip.empty-strip");
  return h(
    "div.strip",
    { title: STATES.filter((s) => states[s]).map((s) => `${states[s]} ${s}`).join(", ") },
    STATES.filter((s) => states[s]).map((s) => h(`span.strip-part.state-${s}`, { style: `flex:${states[s]}` })),
  );
}

export async function render(root) {
  const list = h("div.card.flush");
  const error = h("div.error-box", { hidden: true });
  root.append(
    h(
      "section.page",
      h("div.page-head", h("h1", "Experiments"), h("a.btn.btn-primary", { href: "#/new?kind=sweep" }, "+ New sweep")),
      error,
      list,
    ),
  );

  async function load() {
    try {
      const page = await get(withQuery("/api/experiments", { limit: 200 }));
      const items = Array.isArray(page) ? page : page.items || [];
      error.hidden = true;
      if (!items.length) {
        fill(list, h("div.empty", "No experiments yet. A sweep runs every method over several seeds, as the paper's Fig. 4 compares them."));
        return;
      }
      fill(list, h(
          "table.table#experiments",
          h("thead", h("tr", ["id", "name", "motion", "methods", "seeds", "jobs", "progress", "created"].map((c) => h("th", c)))),
          h(
            "tbody",
            items.map((e) => {
              const states = e.states || {};
              const done = (states.succeeded || 0) + (states.failed || 0) + (states.cancelled || 0);
              const total = (e.job_ids || []).length;
              return h(
                "tr.clickable",
                { dataset: { experimentId: String(e.id) }, onclick: () => (location.hash = `#/experiments/${e.id}`) },
                h("td.mono", h("a", { href: `#/experiments/${e.id}` }, `#${e.id}`)),
                h("td", h("strong", e.name)),
                h("td", e.motion),
                h("td", (e.methods || []).map((m) => h(`span.method.method-${m}`, m))),
                h("td.num", e.seeds),
                h("td.num", total ? `${done}/${total}` : "–"),
                h("td.strip-cell", stateStrip(states, total)),
                h("td.muted", fmtTime(e.created_at)),
              );
            }),
          ),
        ),
      );
    } catch (err) {
      error.textContent = err.message;
      error.hidden = false;
    }
  }
  const reloadSoon = debounce(load, 1000);
  const off = on("job", (j) => {
    if (j.experiment_id) reloadSoon();
  });
  await load();
  return off;
}
