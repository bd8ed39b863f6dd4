// The REST client: one place for the bearer token, JSON handling and the API's error shapes.

const TOKEN_KEY = "mhit.token";

export function getToken() {
  return localStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(token) {
  if (token) localStorage.setItem(TOKEN_KEY, token.trim());
  else localStorage.removeItem(TOKEN_KEY);
}

/** An HTTP error with the parsed body; `fieldErrors` maps a form field to its messages (FastAPI 422). */
export class ApiError extends Error {
  constructor(status, body, message) {
    super(message);
    this.status = status;
    this.body = body;
    this.fieldErrors = status === 422 ? fieldErrorsOf(body) : {};
  }
}

/**
 * FastAPI's 422 body `{"detail": [{"loc": ["body", "iterations"], "msg": "..."}]}` -> {iterations: ["..."]}.
 * Nested locations (`["body", "overrides", "ppo.lr"]`) are reported at their top-level field; a message
 * about the whole body goes under "" so the form can show it above the buttons.
 */
export function fieldErrorsOf(body) {
  const out = {};
  const detail = body && body.detail;
  if (!Array.isArray(detail)) {
    if (typeof detail === "string") out[""] = [detail];
    return out;
  }
  for (const err of detail) {
    const loc = Array.isArray(err.loc) ? err.loc.filter((p) => p !== "body" && p !== "query") : [];
    const field = loc.length ? String(loc[0]) : "";
    const rest = loc.slice(1).join(".");
    let msg = (err.msg || "invalid value").replace(/^Value error, /, "");
    if (rest) msg = `${rest}: ${msg}`;
    (out[field] ||= []).push(msg);
  }
  return out;
}

function messageOf(status, body) {
  if (status === 401) return "Unauthorized: this server needs an API token. Paste it under “Token” (top right).";
  if (status === 403) return "Forbidden: the token was refused.";
  if (body && typeof body.detail === "string") return body.detail;
  if (status === 422) return "Some fields are invalid.";
  if (status === 404) return "Not found.";
  return `Request failed (HTTP ${status}).`;
}

const listeners = new Set();
/** Subscribe to authorization failures, so the shell can show one clear banner. */
export function onAuthError(fn) {
  listeners.add(fn);
  return () => listeners.delete(fn);
}

export async function request(method, path, body) {
  const headers = { Accept: "application/json" };
  const token = getToken();
  if (token) headers.Authorization = `Bearer ${token}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let resp;
  try {
    resp = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  } catch (err) {
    throw new ApiError(0, null, `Cannot reach the server (${err.message}).`);
  }
  const text = await resp.text();
  let data = null;
  if (text) {
    try {
      data = JSON.parse(text);
    } catch {
      data = text;
    }
  }
  if (!resp.ok) {
    const err = new ApiError(resp.status, data, messageOf(resp.status, data));
    if (resp.status === 401 || resp.status === 403) for (const fn of listeners) fn(err);
    throw err;
  }
  return data;
}

export const get = (path) => request("GET", path);
export const post = (path, body) => request("POST", path, body ?? {});

/** Build `path?a=1&b=2`, leaving out empty values. */
export function withQuery(path, params) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) {
    if (v !== undefined && v !== null && v !== "") q.set(k, String(v));
  }
  const s = q.toString();
  return s ? `${path}?${s}` : path;
}

/** `/api/runs/3/artifacts/checkpoints/model_000010.pt`, each segment escaped but the slashes kept. */
export function artifactUrl(runId, name) {
  const parts = String(name).split("/").map(encodeURIComponent).join("/");
  return `/api/runs/${runId}/artifacts/${parts}`;
}

// Names are static for a server's life: fetch them once per page load.
let namesCache = null;
export function names() {
  namesCache ||= Promise.all([get("/api/motions"), get("/api/methods")]).then(([motions, methods]) => ({
    motions: listOf(motions),
    methods: listOf(methods),
  }));
  namesCache.catch(() => (namesCache = null));
  return namesCache;
}

function listOf(x) {
  if (Array.isArray(x)) return x.map((v) => (typeof v === "string" ? v : v.name));
  if (x && Array.isArray(x.items)) return listOf(x.items);
  return [];
}
