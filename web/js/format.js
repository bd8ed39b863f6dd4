// Small formatting and DOM helpers shared by the pages.

/** h("div.card#x", {onclick}, child, "text", [more]) -> an element. Falsy children are skipped. */
export function h(spec, attrs, ...children) {
  const m = /^([a-z0-9]+)?((?:[.#][\w-]+)*)$/i.exec(spec);
  const el = document.createElement((m && m[1]) || "div");
  if (m && m[2]) {
    for (const part of m[2].match(/[.#][\w-]+/g)) {
      if (part[0] === ".") el.classList.add(part.slice(1));
      else el.id = part.slice(1);
    }
  }
  if (attrs !== null && attrs !== undefined && (typeof attrs !== "object" || attrs instanceof Node || Array.isArray(attrs))) {
    children.unshift(attrs);
    attrs = null;
  }
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (k === "class") el.className = v;
    else if (k === "value") el.value = v; // a property: <textarea> has no value attribute
    else if (k in el && typeof v !== "string") el[k] = v;
    else el.setAttribute(k, v === true ? "" : v);
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const c of children) {
    if (c === null || c === undefined || c === false) continue;
    if (Array.isArray(c)) append(el, c);
    else el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
}

/** Replace el's children; like replaceChildren but skipping null/false and flattening arrays. */
export function fill(el, ...children) {
  clear(el);
  append(el, children);
  return el;
}

export function clear(el) {
  while (el.firstChild) el.removeChild(el.firstChild);
  return el;
}

export function fmtNumber(x, digits = 3) {
  if (x === null || x === undefined || x === "") return "–";
  const v = Number(x);
  if (!Number.isFinite(v)) return String(x);
  if (v !== 0 && (Math.abs(v) >= 1e5 || Math.abs(v) < 1e-3)) return v.toExponential(2);
  return Number.isInteger(v) ? String(v) : v.toFixed(digits).replace(/\.?0+$/, "");
}

export function fmtBytes(n) {
  if (n === null || n === undefined) return "–";
  const units = ["B", "KiB", "MiB", "GiB"];
  let v = Number(n);
  let i = 0;
  while (v >= 1024 && i < units.length - 1) {
    v /= 1024;
    i += 1;
  }
  return `${i ? v.toFixed(1) : v} ${units[i]}`;
}

export function parseTime(t) {
  if (!t) return null;
  // Naive ISO strings from the server are UTC.
  const s = typeof t === "string" && !/[zZ]|[+-]\d\d:?\d\d$/.test(t) ? `${t}Z` : t;
  const d = new Date(s);
  return Number.isNaN(d.getTime()) ? null : d;
}

export function fmtTime(t) {
  const d = parseTime(t);
  if (!d) return "–";
  const now = new Date();
  const sameDay = d.toDateString() === now.toDateString();
  return sameDay
    ? d.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit" })
    : d.toLocaleString([], { month: "short", day: "numeric", hour: "2-digit", minute: "2-digit" });
}

export function fmtDuration(seconds) {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "–";
  const s = Math.max(0, Math.round(seconds));
  if (s < 60) return `${s}s`;
  if (s < 3600) return `${Math.floor(s / 60)}m ${String(s % 60).padStart(2, "0")}s`;
  return `${Math.floor(s / 3600)}h ${String(Math.floor((s % 3600) / 60)).padStart(2, "0")}m`;
}

/** Wall time of a job: finished - started, or now - started while it runs. */
export function jobDuration(job) {
  const start = parseTime(job.started_at);
  if (!start) return null;
  const end = parseTime(job.finished_at) || new Date();
  return (end - start) / 1000;
}

export const ACTIVE_STATES = new Set(["queued", "running", "cancelling"]);
export const STATES = ["queued", "running", "cancelling", "succeeded", "failed", "cancelled"];

export function stateBadge(state) {
  return h(`span.badge.state-${state || "unknown"}`, { title: state }, state || "?");
}

export function progressBar(job) {
  const p = Math.max(0, Math.min(1, Number(job.progress) || 0));
  // Iterations done from the server's progress (job.iteration is the last stored index, which may be 0-based).
  const label = job.iterations ? `${Math.round(p * job.iterations)} / ${job.iterations}` : `${Math.round(p * 100)}%`;
  return h(
    `div.progress.state-${job.state}`,
    { role: "progressbar", "aria-valuenow": String(Math.round(p * 100)), "aria-valuemin": "0", "aria-valuemax": "100" },
    h("div.progress-fill", { style: `width:${(p * 100).toFixed(1)}%` }),
    h("span.progress-label", label),
  );
}

export function debounce(fn, ms) {
  let timer = null;
  return (...args) => {
    clearTimeout(timer);
    timer = setTimeout(() => fn(...args), ms);
  };
}

/** Run fn at most once per `ms`, always running the last call. */
export function throttle(fn, ms) {
  let last = 0;
  let timer = null;
  return (...args) => {
    const wait = last + ms - Date.now();
    clearTimeout(timer);
    if (wait <= 0) {
      last = Date.now();
      fn(...args);
    } else {
      timer = setTimeout(() => {
        last = Date.now();
        fn(...args);
      }, wait);
    }
  };
}
