// One Server-Sent Events connection for the whole page, fanned out to the views that listen.
// EventSource reconnects by itself (and sends Last-Event-ID so the server can resume); we only track
// the connection state for the "live" indicator and tell views when they may have missed events.

const handlers = { job: new Set(), metrics: new Set(), status: new Set(), reconnect: new Set() };
let source = null;
let state = "connecting";
let everOpen = false;

function emit(kind, payload) {
  for (const fn of handlers[kind]) {
    try {
      fn(payload);
    } catch (err) {
      console.error(`event handler (${kind}) failed`, err);
    }
  }
}

function setState(next) {
  state = next;
  emit("status", next);
}

export function connect() {
  if (source) return;
  source = new EventSource("/api/events");
  source.addEventListener("open", () => {
    if (everOpen) emit("reconnect");
    everOpen = true;
    setState("live");
  });
  source.addEventListener("error", () => {
    setState(source.readyState === EventSource.CLOSED ? "closed" : "reconnecting");
    if (source.readyState === EventSource.CLOSED) {
      // The server refused the stream (e.g. restarted with another route); try again later.
      source = null;
      setTimeout(connect, 5000);
    }
  });
  for (const kind of ["job", "metrics"]) {
    source.addEventListener(kind, (ev) => {
      let data;
      try {
        data = JSON.parse(ev.data);
      } catch {
        return;
      }
      emit(kind, data);
    });
  }
}

/** Listen to `job`, `metrics`, `status` (connection state) or `reconnect`; returns the unsubscribe. */
export function on(kind, fn) {
  handlers[kind].add(fn);
  if (kind === "status") fn(state);
  return () => handlers[kind].delete(fn);
}
